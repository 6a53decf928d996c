"""Skill sequencing: cascade TP-HSMM skills into a super-HSMM, plan from a start to a goal, reproduce.

Follows "Fast Learning and Sequencing of Object-centric Manipulation Skills" (Rozo, Guo et al.):

- `cascade(skills, alpha)`: block-diagonal within-skill transitions; from each final state f of
  skill d to each starting state i of skill d+1 (Sec. III),

      a_fi proportional to exp(-alpha * sum_{p shared} KL(N(mu_f^(p), Sigma_f^(p)) || N(mu_i^(p), Sigma_i^(p)))),

  taken with the probability e_f that a segment in f ends skill d (the rest of f's row keeps the
  skill's own transitions).
- `plan`: the modified Viterbi with only the first observation (the robot's start) and the last
  (the goal) present: the jointly most probable state sequence over a horizon T, with emissions
  at the given task parameters from the product of Gaussians.
- `reproduce`: the forward-variable prediction, s_t = argmax_k p(s_t = k, xi_0) with no future
  observations (Sec. II-A), and `independent` runs it skill after skill (the baseline: each
  skill rolled out on its own, starting where the previous one ended).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from hsmm import gaussian, tpgmm
from hsmm.inference import duration_logpmf, forward, viterbi
from hsmm.kernels import HSMMParams
from hsmm.learn import Skill, hsmm_params
from lfd_common.validate import check_array, check_int, check_positive, is_concrete

TaskFrames = Mapping[str, tuple]  # frame name -> (A [d, d], b [d])


@flax.struct.dataclass
class Cascade:
    """A super-HSMM over the skills of a plan.

    Fields:
      params: HSMMParams over K = sum_d K_d states (skill d's states at offsets[d]..offsets[d+1]-1),
        plus, with normalize="pairs" and several skills, one absorbing failure state at index K - 1;
        log_dur padded with -inf to the largest D.
      skills: the skills, in plan order (their emissions give each state's Gaussians).
      skill_of_state: [K] int32, the skill index of each super-state (-1 for the failure state).
      kl: tuple of [K_d, K_{d+1}] arrays: sum over shared frames of KL(N_f^(p) || N_i^(p)) for
        every (f, i) pair between consecutive skills.
      offsets: (static) state offsets, length n_skills + 1.
      final_states: (static) super-state indices of the last skill's end states.
    """

    params: HSMMParams
    skills: tuple
    skill_of_state: jax.Array
    kl: tuple
    offsets: tuple[int, ...] = flax.struct.field(pytree_node=False)
    final_states: tuple[int, ...] = flax.struct.field(pytree_node=False)


class Plan(NamedTuple):
    """A state sequence over a horizon with the Gaussians to track.

    Fields:
      states: [T] int32 super-states s_t.
      skill: [T] int32 skill index of s_t.
      means: [T, d] world mean mu_{s_t} at the task parameters.
      covs: [T, d, d] world covariance Sigma_{s_t}.
      log_prob: scalar, log P of the segmentation (Viterbi) or of the start (reproduction).
    """

    states: jax.Array
    skill: jax.Array
    means: jax.Array
    covs: jax.Array
    log_prob: jax.Array


# --------------------------------------------------------------------------- cascade


def transition_kl(first: Skill, second: Skill) -> jax.Array:
    """[K1, K2] sum over frames shared by name of KL(N(mu_f^(p), Sigma_f^(p)) || N(mu_i^(p), Sigma_i^(p)))."""
    shared = [n for n in first.frame_names if n in second.frame_names]
    total = jnp.zeros((first.n_states, second.n_states), first.emissions.means.dtype)
    for name in shared:
        p, q = first.frame_names.index(name), second.frame_names.index(name)
        m0, c0 = first.emissions.means[:, p], first.emissions.covs[:, p]
        m1, c1 = second.emissions.means[:, q], second.emissions.covs[:, q]
        total = total + jax.vmap(lambda a, b: jax.vmap(lambda c, e: gaussian.kl(a, b, c, e))(m1, c1))(m0, c0)
    return total


def cascade(skills: Sequence[Skill], alpha: float, *, normalize: str = "pairs") -> Cascade:
    """Cascade skills into one super-HSMM (Sec. III of the sequencing paper).

    Within skill d the transitions are the skill's own. A final state f of skill d (not the last
    skill) leaves the skill with probability e_f (`Skill.log_exit`; its within-skill transitions
    are scaled by 1 - e_f) and then goes to a starting state i of skill d+1 with

        a_fi = e_f w_fi,  w_fi proportional to exp(-alpha * KL_fi),  KL_fi = sum_p shared KL(N_f^(p) || N_i^(p)).

    normalize="pairs" (default) normalises w over all (final, starting) pairs of the junction, as
    in the paper's "repeated for all pairs": a final state whose Gaussians do not match any start
    of the next skill keeps little probability of going on, so the plan picks the mode of a
    multi-modal skill that the next skill continues from. The mass 1 - sum_i a_fi goes to one
    extra absorbing "failure" state (the last super-state) that explains no observation, so every
    row still sums to 1. normalize="rows" normalises w over i for each f (softmax): every final
    state continues equally well, and no failure state is added.

    Args:
      skills: the plan's skills in order (at least one), all with the same data dimension d.
      alpha: blending constant >= 0; alpha > 0 needs every consecutive pair to share a frame name.
      normalize: "pairs" or "rows".
    Returns:
      Cascade.
    Raises:
      ValueError: no skills, mismatched dimensions, skills without end or start states, or
        alpha > 0 with consecutive skills sharing no frame.
    """
    skills = tuple(skills)
    if not skills or not all(isinstance(s, Skill) for s in skills):
        raise ValueError(f"skills: expected a non-empty sequence of Skill, got {[type(s).__name__ for s in skills]}")
    alpha = check_positive("alpha", alpha, allow_zero=True)
    if normalize not in ("pairs", "rows"):
        raise ValueError(f"normalize: expected 'pairs' or 'rows', got {normalize!r}")
    d = skills[0].emissions.means.shape[-1]
    for j, s in enumerate(skills):
        if s.emissions.means.shape[-1] != d:
            raise ValueError(f"skills[{j}]: expected data dimension {d}, got {s.emissions.means.shape[-1]}")
        if j + 1 < len(skills):
            nxt = skills[j + 1]
            if alpha > 0 and not set(s.frame_names) & set(nxt.frame_names):
                raise ValueError(f"skills[{j}] {s.frame_names} and skills[{j + 1}] {nxt.frame_names}: no shared frame, "
                                 f"but alpha = {alpha} > 0 needs one to compare final and starting states")
            if not s.end_states or not nxt.start_states:
                raise ValueError(f"skills[{j}]: expected end states and skills[{j + 1}] start states, got "
                                 f"{s.end_states} and {nxt.start_states}")
    sizes = [s.n_states for s in skills]
    offsets = tuple(int(o) for o in np.concatenate([[0], np.cumsum(sizes)]))
    with_fail = normalize == "pairs" and len(skills) > 1
    K = offsets[-1] + int(with_fail)
    D = max(s.max_duration for s in skills)
    dtype = skills[0].log_trans.dtype
    log_trans = jnp.full((K, K), -jnp.inf, dtype)
    log_dur = jnp.full((K, D), -jnp.inf, dtype)
    log_init = jnp.full((K,), -jnp.inf, dtype).at[: sizes[0]].set(skills[0].log_init)
    if with_fail:
        log_dur = log_dur.at[-1, 0].set(0.0)  # the failure state: any pmf works, it never explains data
    kls = []
    for j, s in enumerate(skills):
        lo, hi = offsets[j], offsets[j + 1]
        log_dur = log_dur.at[lo:hi, : s.max_duration].set(duration_logpmf(s.dur_mean, s.dur_std, s.max_duration))
        if j + 1 == len(skills):
            log_trans = log_trans.at[lo:hi, lo:hi].set(s.log_trans)
            continue
        nxt = skills[j + 1]
        kl = transition_kl(s, nxt)
        kls.append(kl)
        is_end = jnp.zeros(s.n_states, bool).at[jnp.array(s.end_states)].set(True)
        is_start = jnp.zeros(nxt.n_states, bool).at[jnp.array(nxt.start_states)].set(True)
        no_succ = ~jnp.any(jnp.isfinite(s.log_trans), axis=1)
        # a final state with no within-skill successor leaves with probability 1
        log_exit = jnp.where(is_end, jnp.where(no_succ, 0.0, s.log_exit), -jnp.inf)
        log_stay = jnp.where(is_end, jnp.log1p(-jnp.exp(jnp.minimum(log_exit, -1e-30))), 0.0)
        within = jnp.where(jnp.isfinite(s.log_trans), s.log_trans + log_stay[:, None], -jnp.inf)
        pair = is_end[:, None] & is_start[None, :]
        score = jnp.where(pair, -alpha * kl, -jnp.inf)
        if normalize == "rows":
            w = jax.nn.log_softmax(jnp.where(is_start[None, :], score, -jnp.inf), axis=1)
        else:
            w = score - jax.scipy.special.logsumexp(score)
        cross = jnp.where(pair, w + log_exit[:, None], -jnp.inf)
        log_trans = log_trans.at[lo:hi, lo:hi].set(within)
        log_trans = log_trans.at[lo:hi, hi:offsets[j + 2]].set(cross)
        if with_fail:
            # what the junction does not pass on: log(e_f - sum_i a_fi) = log e_f + log(1 - sum_i w_fi)
            row_w = jax.scipy.special.logsumexp(jnp.where(pair, w, -jnp.inf), axis=1)
            fail = log_exit + jnp.log1p(-jnp.exp(jnp.minimum(row_w, 0.0)))
            log_trans = log_trans.at[lo:hi, -1].set(jnp.where(is_end, fail, -jnp.inf))
    skill_of_state = np.repeat(np.arange(len(skills)), sizes)
    if with_fail:
        skill_of_state = np.concatenate([skill_of_state, [-1]])
    final = tuple(offsets[-2] + k for k in skills[-1].end_states)
    return Cascade(HSMMParams(log_init, log_trans, log_dur), skills, jnp.asarray(skill_of_state, jnp.int32),
                   tuple(kls), offsets, final)


# --------------------------------------------------------------------------- emissions at task parameters


def _skill_frames(skill: Skill, task_frames: TaskFrames, where: str) -> gaussian.Frames:
    missing = [n for n in skill.frame_names if n not in task_frames]
    if missing:
        raise ValueError(f"task_frames: {where} needs frames {list(skill.frame_names)}, missing {missing}; "
                         f"has {sorted(task_frames)}")
    A = jnp.stack([jnp.asarray(task_frames[n][0]) for n in skill.frame_names])
    b = jnp.stack([jnp.asarray(task_frames[n][1]) for n in skill.frame_names])
    frames = gaussian.Frames(A, b)
    gaussian.check_frames("task_frames", frames, ("P",))
    return frames


def skill_gaussians(skill: Skill, task_frames: TaskFrames) -> gaussian.Gaussian:
    """The skill's states in the world at the task parameters (product over its frames): mean [K, d], cov [K, d, d]."""
    return tpgmm.world_gaussians(skill.emissions, _skill_frames(skill, task_frames, "skill"))


def cascade_gaussians(casc: Cascade, task_frames: TaskFrames) -> gaussian.Gaussian:
    """Every super-state's world Gaussian: mean [K, d], cov [K, d, d] (N(0, I) for the failure state)."""
    parts = [tpgmm.world_gaussians(s.emissions, _skill_frames(s, task_frames, f"skills[{j}]"))
             for j, s in enumerate(casc.skills)]
    mean = jnp.concatenate([p.mean for p in parts])
    cov = jnp.concatenate([p.cov for p in parts])
    extra = casc.params.log_init.shape[0] - mean.shape[0]
    if extra:  # the failure state: a placeholder Gaussian (it is given log b = -inf wherever xi is observed)
        d = mean.shape[-1]
        mean = jnp.concatenate([mean, jnp.zeros((extra, d), mean.dtype)])
        cov = jnp.concatenate([cov, jnp.broadcast_to(jnp.eye(d, dtype=cov.dtype), (extra, d, d))])
    return gaussian.Gaussian(mean, cov)


def _obs_log_lik(x, world: gaussian.Gaussian, dims):
    idx = jnp.asarray(dims)
    return jax.vmap(lambda m, c: gaussian.log_pdf(x[idx], m[idx], c[jnp.ix_(idx, idx)]))(world.mean, world.cov)


# --------------------------------------------------------------------------- planning


@functools.partial(jax.jit, static_argnames=("horizon", "goal_dims", "end_in_final", "offsets", "final_states"))
def _plan_kernel(params, world, skill_of_state, start, goal, allowed, *, horizon, goal_dims, end_in_final, offsets,
                 final_states):
    K = params.log_init.shape[0]
    d = start.shape[0]
    # states outside `allowed` can neither start the plan nor be entered (rows stay unnormalised:
    # the result is the best path of the full model among those that avoid them)
    params = params._replace(log_init=jnp.where(allowed, params.log_init, -jnp.inf),
                             log_trans=jnp.where(allowed[None, :], params.log_trans, -jnp.inf))
    ll = jnp.zeros((horizon, K), start.dtype)
    real = skill_of_state >= 0  # the failure state explains no observation
    ll = ll.at[0].set(jnp.where(real, _obs_log_lik(start, world, tuple(range(d))), -jnp.inf))
    last = jnp.where(real, _obs_log_lik(goal, world, goal_dims), -jnp.inf)
    if end_in_final:
        ok = jnp.zeros(K, bool).at[jnp.array(final_states)].set(True)
        last = jnp.where(ok, last, -jnp.inf)
    ll = ll.at[horizon - 1].set(last)
    mask = jnp.zeros(horizon, bool).at[0].set(True).at[horizon - 1].set(True)
    res = viterbi(params, ll, mask)
    s = jnp.maximum(res.states, 0)
    return Plan(res.states, skill_of_state[s], world.mean[s], world.cov[s], res.log_prob)


def plan(casc: Cascade, task_frames: TaskFrames, start, goal, horizon: int, *, goal_dims: Sequence[int] | None = None,
         end_in_final: bool = True, allowed=None) -> Plan:
    """Jointly most probable state sequence from `start` to `goal` (modified Viterbi, Sec. III).

    Only xi_0 = start and xi_{T-1} = goal are observed: b~_j(xi_t) = N(xi_t | mu_j, Sigma_j) at
    t = 0 and t = T-1 (the world Gaussians at the task parameters), 1 in between; then
    delta_t(j) = max_d max_{i != j} delta_{t-d}(i) a_ij p_j(d) prod b~_j.

    Args:
      casc: the cascade.
      task_frames: frame name -> (A [d, d], b [d]) for every frame any skill uses.
      start: [d] the robot's current point (position + gripper).
      goal: [d] the goal point (only `goal_dims` of it are used).
      horizon: T, number of steps of the plan.
      goal_dims: observed coordinates of the goal (default all), e.g. (0, 1) for a position-only goal.
      end_in_final: the last segment must be an end state of the last skill (the task is done).
      allowed: optional [K] bool, the super-states the plan may visit (default all), e.g. the
        states of one grasp mode: the result is the most probable segmentation of the full model
        among those that visit only allowed states (a_ij and pi_j of the others set to 0, rows
        not renormalised), so log_probs of plans over different `allowed` sets compare.
    Returns:
      Plan; log_prob is -inf if the goal cannot be reached within the horizon.
    """
    world = cascade_gaussians(casc, task_frames)
    d = world.mean.shape[-1]
    check_array("start", start, (d,))
    check_array("goal", goal, (d,))
    T = check_int("horizon", horizon, low=2)
    if end_in_final and not casc.final_states:
        raise ValueError("casc: end_in_final needs end states in the last skill, which has none")
    dims = tuple(range(d)) if goal_dims is None else tuple(int(i) for i in goal_dims)
    if not dims or min(dims) < 0 or max(dims) >= d or len(set(dims)) != len(dims):
        raise ValueError(f"goal_dims: expected distinct indices in [0, {d}), got {goal_dims!r}")
    K = casc.params.log_init.shape[0]
    if allowed is None:
        allowed = jnp.ones(K, bool)
    check_array("allowed", allowed, (K,), dtype="bool")
    if is_concrete(allowed) and not np.any(np.asarray(allowed)):
        raise ValueError("allowed: no state is allowed")
    return _plan_kernel(casc.params, world, casc.skill_of_state, jnp.asarray(start, world.mean.dtype),
                        jnp.asarray(goal, world.mean.dtype), jnp.asarray(allowed, bool), horizon=T, goal_dims=dims,
                        end_in_final=bool(end_in_final), offsets=casc.offsets, final_states=casc.final_states)


# --------------------------------------------------------------------------- forward-variable reproduction


@functools.partial(jax.jit, static_argnames=("horizon",))
def _reproduce_kernel(params, world, start, *, horizon):
    K = params.log_init.shape[0]
    d = start.shape[0]
    ll = jnp.zeros((horizon, K), start.dtype).at[0].set(_obs_log_lik(start, world, tuple(range(d))))
    mask = jnp.zeros(horizon, bool).at[0].set(True)
    res = forward(params, ll, mask, censored=True)
    s = jnp.argmax(res.log_occupancy, axis=1).astype(jnp.int32)
    return s, world.mean[s], world.cov[s], res.log_likelihood


def reproduce(skill: Skill, task_frames: TaskFrames, start, horizon: int) -> Plan:
    """Forward-variable reproduction of one skill: s_t = argmax_k p(s_t = k, xi_0 = start), t < horizon.

    Only the start is observed; the occupancy log p(s_t = k, xi_0) of `forward` predicts the
    marginally most likely state at every later step from the durations and transitions alone
    (eq. (2) with N(xi_l | .) = 1 for l > 0).

    Returns:
      Plan with skill = 0 everywhere and log_prob = log p(xi_0) under the skill.
    """
    world = skill_gaussians(skill, task_frames)
    d = world.mean.shape[-1]
    check_array("start", start, (d,))
    T = check_int("horizon", horizon, low=1)
    s, m, c, lp = _reproduce_kernel(hsmm_params(skill), world, jnp.asarray(start, world.mean.dtype), horizon=T)
    return Plan(s, jnp.zeros_like(s), m, c, lp)


def independent(skills: Sequence[Skill], task_frames: TaskFrames, start, horizons: Sequence[int]) -> Plan:
    """Baseline: execute the skills one after the other, each by its own forward-variable reproduction.

    Skill d starts at the world mean of the last predicted state of skill d-1 (skill 0 at `start`)
    and runs for horizons[d] steps; nothing looks ahead to the next skill or the goal.

    Returns:
      Plan over sum(horizons) steps; `states` are super-state indices (as in `cascade`), log_prob
      the sum of the per-skill start log-probabilities.
    """
    skills = tuple(skills)
    if len(horizons) != len(skills):
        raise ValueError(f"horizons: expected {len(skills)} entries (one per skill), got {len(horizons)}")
    parts, x, off = [], jnp.asarray(start), 0
    for j, (s, h) in enumerate(zip(skills, horizons)):
        p = reproduce(s, task_frames, x, int(h))
        parts.append(p._replace(states=p.states + off, skill=jnp.full_like(p.skill, j)))
        x = p.means[-1]
        off += s.n_states
    return Plan(*(jnp.concatenate([getattr(p, f) for p in parts]) for f in ("states", "skill", "means", "covs")),
                sum(p.log_prob for p in parts))
