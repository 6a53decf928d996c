"""Helpers shared by `armdn`, `hsmm`, `envs` and `experiments`; they depend on numpy and jax only.

Modules: `validate` (argument checks at the public entry points), `io` (atomic file writes),
`geometry` (rotations, the minimum-jerk profile), `masks` (valid steps of padded sequences),
`stats` (success rates and intervals), `sharding` (sweeps over devices and processes).
"""
