"""`python -m experiments hsmm-scenes`: TP-HSMM skills sequenced for pick-and-place and stacking in the MJX scenes.

The pipeline of "Fast Learning and Sequencing of Object-centric Manipulation Skills" (Rozo, Guo
et al.) in the Sawyer scenes, with `experiments/hsmm_skills_demo.py`'s structure:

1. Demonstrations: an `envs.data` dataset per scene (`--pick-place-demos PATH`, `--stack-demos
   PATH`) or fresh ones from the scripted expert (`experiments.demos.generate`); at most 50.
2. Skills, learned separately from the expert's phase labels (reach, grasp, transport, place,
   release), each a TP-HSMM (`hsmm.learn.fit`, k-means initialisation with restarts) over the
   task-space point xi = (p [3], g, s): p the commanded end-effector position (FK of the joint
   targets), g the gripper command, s in [0, 1] the progress of the wrist rotation from the home
   orientation R_0 to the grasp orientation R_g (s = angle(R_0, R) / angle(R_0, R_g)). Frames
   (A_p, b_p) from the demos' frames_A / frames_b act on p and leave (g, s) unchanged:
   reach, grasp: (world, object); transport: (object, target); place, release: (target).
   The grasp has two modes (from above, from the side): one reach and one release skill hold
   both modes (their paths differ: descent from above or from the side, retreat up or back),
   the grasp skill itself is one skill whose two modes lie 6 mm apart in position; each state
   is labelled by the fraction of side-grasp data it explains.
3. Sequencing: `hsmm.cascade` (KL transitions, pair normalisation), the modified Viterbi
   (`hsmm.plan`) from the robot's start xi_0 = (p_home, 0, 0) to a goal with the gripper open
   and the wrist turned (g = 0, s = 1, last state an end state of release) at the episode's
   object / target poses, once per grasp mode over the states that mode's data explains
   (`allowed`; a state whose data is at least 25% of a mode belongs to it) and the more probable
   plan kept, LQT (`hsmm.lqt.track`) for a smooth path, the expert's grasp orientation for that mode
   (`envs.expert.grasp_rotation`, slerped from R_0 by s), IK (`envs.sawyer.ik_path`), and an
   open-loop replay of the joint targets + gripper commands by step index.
4. Baseline: the same skills executed independently (`hsmm.independent`: each skill's
   forward-variable reproduction from where the previous one ended), executed the same way.
5. Metrics over fresh episodes (reset keys `jax.random.split(jax.random.key(seed), n)`, a seed
   the demonstrations did not use): success rate with a 95% Wilson interval and the final
   distance of the block to the target, for the plan, the independent skills and the expert on
   the same episodes. Writes results.json and a top/side-view plot of gripper paths.

The learned skills are saved as `<out>/skills_<scene>.npz` (`save_model`; read back with
`load_model`).

Reuse (side-by-side with other methods on the same episodes): `evaluate(env, model, reset_keys)`
returns per-episode success and final block distance; `run_episodes` executes any per-episode
params with any Policy from explicit reset keys.

The episodes have no mid-episode target change (`--goal-change-prob 0`): the plan is computed
once, before the rollout, from the poses at reset, and replayed open loop.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "hsmm_scenes"
SCENES = ("pick_place", "stack")
SKILL_NAMES = ("reach", "grasp", "transport", "place", "release")
D_DATA = 5  # (x, y, z, gripper, rotation progress)
ABOVE, SIDE = 0, 1
MODE_SHARE = 0.25  # a state belongs to a grasp mode when at least this share of its data has that mode


@dataclasses.dataclass(frozen=True)
class Config:
    scenes: tuple[str, ...] = dataclasses.field(default=SCENES, metadata={
        "help": "scenes to run (pick_place, stack)"})
    pick_place_demos: str = dataclasses.field(default="", metadata={
        "help": "pick_place dataset (.npz, envs.data); empty: generate with the expert (seed --demo-seed)"})
    stack_demos: str = dataclasses.field(default="", metadata={
        "help": "stack dataset (.npz, envs.data); empty: generate with the expert (seed --demo-seed)"})
    n_demos: int = dataclasses.field(default=50, metadata={"help": "demonstrations per scene (at most 50)"})
    demo_seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed of generated demonstrations"})
    n_states: tuple[int, ...] = dataclasses.field(default=(10, 3, 6, 3, 6), metadata={
        "help": "HSMM states of reach, grasp, transport, place, release"})
    n_iter: int = dataclasses.field(default=30, metadata={"help": "EM iterations per skill"})
    n_init: int = dataclasses.field(default=4, metadata={"help": "k-means restarts per skill (best kept)"})
    reg: float = dataclasses.field(default=1e-5, metadata={"help": "covariance regularisation (m^2)"})
    alpha: float = dataclasses.field(default=1.0, metadata={"help": "KL blending constant of the cascade"})
    lqt_r: float = dataclasses.field(default=1e-2, metadata={"help": "LQT control weight (double integrator)"})
    n_episodes: int = dataclasses.field(default=1000, metadata={"help": "evaluation episodes per scene"})
    batch: int = dataclasses.field(default=64, metadata={
        "help": "episodes simulated together (on the CPU Warp backend, batches of 250 stalled in the rollout)"})
    seed: int = dataclasses.field(default=1, metadata={"help": "PRNG seed of the evaluation episodes' reset keys"})
    n_expert: int = dataclasses.field(default=250, metadata={
        "help": "episodes (the first ones) also run by the scripted expert, as a reference (0: none)"})
    goal_change_prob: float = dataclasses.field(default=0.0, metadata={
        "help": "probability of a mid-episode target change in the evaluation episodes (open-loop plans: 0)"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    n_plot: int = dataclasses.field(default=4, metadata={"help": "episodes drawn in the path plot"})
    out: str = dataclasses.field(default=str(RESULTS), metadata={"help": "output folder (results.json, plots)"})

    def __post_init__(self):
        bad = [s for s in self.scenes if s not in SCENES]
        if not self.scenes or bad:
            raise ValueError(f"scenes: expected some of {SCENES}, got {self.scenes!r}")
        if not 1 <= self.n_demos <= 50:
            raise ValueError(f"n_demos: expected 1..50, got {self.n_demos}")
        if len(self.n_states) != len(SKILL_NAMES) or min(self.n_states) < 2:
            raise ValueError(f"n_states: expected {len(SKILL_NAMES)} ints >= 2 ({SKILL_NAMES}), got {self.n_states}")
        for name in ("n_episodes", "batch", "n_iter", "n_init"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.seed == self.demo_seed and not (self.pick_place_demos and self.stack_demos):
            raise ValueError(f"seed: the evaluation seed must differ from the demonstrations' (demo_seed = "
                             f"{self.demo_seed}), got {self.seed}")
        if not 0.0 <= self.goal_change_prob <= 1.0:
            raise ValueError(f"goal_change_prob: expected in [0, 1], got {self.goal_change_prob}")


def check_scene(scene: str) -> str:
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {SCENES}, got {scene!r}")
    return scene


# --------------------------------------------------------------------------- demonstrations


def load_demos(scene: str, path: str = "", n: int = 50, seed: int = 0):
    """The scene's demonstrations: `envs.data.load(path)` (first n) or n fresh expert demos (seed).

    Raises:
      ValueError: unknown scene, a missing / invalid file, a dataset of another scene, n outside 1..50.
    """
    from envs import data

    check_scene(scene)
    if not 1 <= int(n) <= 50:
        raise ValueError(f"n: expected 1..50 demonstrations, got {n}")
    if path:
        demos = data.load(path)
        if str(demos.task) != scene:
            raise ValueError(f"{path}: expected a {scene} dataset, got task {str(demos.task)!r}")
        if len(demos.lengths) < n:
            raise ValueError(f"{path}: expected at least {n} demonstrations, got {len(demos.lengths)}")
        return data.Demos(*(x[:n] if np.ndim(x) and x.shape[0] == len(demos.lengths) and k not in
                            ("phase_names", "frame_names") else x for k, x in demos._asdict().items()))
    from experiments import demos as D

    out, _ = D.generate(D.Config(task=scene, n=int(n), seed=int(seed), batch=min(64, int(n)), plot=0,
                                 out="unused.npz"))
    return out


def rotation_angle(r0: jax.Array, r1: jax.Array) -> jax.Array:
    """Geodesic angle between rotations: arccos((tr(R0^T R1) - 1) / 2)."""
    return jnp.arccos(jnp.clip((jnp.trace(r0.T @ r1) - 1.0) / 2.0, -1.0, 1.0))


def task_space(demos) -> np.ndarray:
    """World data xi_t = (FK position of the joint targets [3], gripper command, rotation progress s) [N, T, 5].

    s_t = angle(R_0, R_t) / angle(R_0, R_g) (clipped to [0, 1]), R_t the FK rotation of the
    targets, R_0 the first, R_g the one at the first grasp-phase step: the fraction of the slerp
    from the home orientation to the grasp orientation (the expert's rotation profile).
    """
    from envs import sawyer

    kin = sawyer.default_kinematics()
    q = jnp.asarray(demos.action[..., :7])
    pos, rot = jax.vmap(jax.vmap(lambda x: sawyer.fk(kin, x)))(q)
    phase = np.asarray(demos.phase)
    first_grasp = np.argmax(phase == 1, axis=1)
    rg = rot[jnp.arange(q.shape[0]), first_grasp]
    r0 = rot[:, 0]
    ang = jax.vmap(jax.vmap(rotation_angle, (None, 0)))(r0, rot)
    total = jax.vmap(rotation_angle)(r0, rg)
    s = jnp.clip(ang / jnp.maximum(total, 1e-6)[:, None], 0.0, 1.0)
    return np.concatenate([np.asarray(pos), np.asarray(demos.action[..., 7:8]), np.asarray(s)[..., None]],
                          axis=-1).astype(np.float32)


def skill_frames(scene: str) -> dict[str, tuple[str, ...]]:
    """Frame names of each skill (the scene's names: world, object, target)."""
    from envs import expert

    world, obj, tgt = expert.frame_names(check_scene(scene))
    return {"reach": (world, obj), "grasp": (world, obj), "transport": (obj, tgt), "place": (tgt,),
            "release": (tgt,)}


def frames5(A3, b3):
    """Frames over xi = (p, g, s) from position frames: A = blockdiag(A3, I_2), b = (b3, 0, 0)."""
    from hsmm import gaussian as G

    return G.make_frames(A3, b3, n_extra=D_DATA - 3)


def segment(x: np.ndarray, phase: np.ndarray, lengths: np.ndarray, label: int):
    """The steps of each demo with phase == label, left-aligned and padded: ([N, T_j, d], lengths [N]).

    Raises:
      ValueError: a demo without that phase, or with it in more than one piece.
    """
    rows, lens = [], []
    for n in range(len(lengths)):
        idx = np.flatnonzero(phase[n, :lengths[n]] == label)
        if idx.size == 0 or np.any(np.diff(idx) != 1):
            raise ValueError(f"demos: demonstration {n} has phase {label} ({SKILL_NAMES[label]}) "
                             f"{'missing' if idx.size == 0 else 'in several pieces'}")
        rows.append(x[n, idx])
        lens.append(idx.size)
    T = max(lens)
    out = np.zeros((len(rows), T, x.shape[-1]), np.float32)
    for n, r in enumerate(rows):
        out[n, :len(r)] = r
        out[n, len(r):] = r[-1]
    return out, np.asarray(lens, np.int32)


# --------------------------------------------------------------------------- learning


class SceneModel(NamedTuple):
    """The learned skills of one scene.

    Fields:
      scene: "pick_place" or "stack".
      skills: the 5 Skills in SKILL_NAMES order (frames `skill_frames(scene)`).
      side_fraction: per skill, [K_j] the fraction of the data that state k explains (hard
        assignment by emission likelihood) coming from side-grasp demonstrations.
      log_likelihood: per skill, the EM log-likelihood trace [n_iter + 1].
      frame_names: the scene's frame names (world, object, target).
    """

    scene: str
    skills: tuple
    side_fraction: tuple
    log_likelihood: tuple
    frame_names: tuple


def learn_skills(scene: str, demos, n_states=(10, 3, 6, 3, 6), *, n_iter: int = 30, n_init: int = 4,
                 reg: float = 1e-5, key: jax.Array | None = None) -> SceneModel:
    """Learn the 5 skills separately (each from its phase's segments only) with `hsmm.learn.fit`."""
    from hsmm import learn

    check_scene(scene)
    key = jax.random.key(0) if key is None else key
    x = task_space(demos)
    lengths = np.asarray(demos.lengths)
    phase = np.asarray(demos.phase)
    modes = np.asarray(demos.grasp_mode)
    names = tuple(str(n) for n in demos.frame_names)
    frames = skill_frames(scene)
    skills, side, lls = [], [], []
    for j, name in enumerate(SKILL_NAMES):
        xs, ls = segment(x, phase, lengths, j)
        idx = [names.index(f) for f in frames[name]]
        fr = frames5(np.asarray(demos.frames_A)[:, idx], np.asarray(demos.frames_b)[:, idx])
        fit = learn.fit(xs, ls, fr, int(n_states[j]), frames[name], init="kmeans", n_iter=n_iter, n_init=n_init,
                        reg=reg, key=jax.random.fold_in(key, j), time_weight=1.0)
        skills.append(fit.skill)
        lls.append(np.asarray(fit.log_likelihood))
        side.append(_side_fraction(fit.skill, xs, ls, fr, modes))
    return SceneModel(scene, tuple(skills), tuple(side), tuple(lls), names)


_SKILL_ARRAYS = ("log_init", "log_trans", "dur_mean", "dur_std", "log_start", "log_end", "log_exit", "mean_length")
MODEL_FORMAT = 1


def save_model(path: str | Path, model: SceneModel) -> Path:
    """Write the learned skills to `path` (.npz, no pickles) atomically (temporary file + rename):
    per skill j the arrays `j/<field>` (emissions, HSMM, side fraction, EM trace) and one JSON
    `meta` (scene, frame names, each skill's static fields)."""
    import json

    from envs.data import savez_atomic

    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {str(path)!r}")
    check_scene(model.scene)
    arrays, statics = {}, []
    for j, sk in enumerate(model.skills):
        arrays |= {f"{j}/{f}": np.asarray(getattr(sk, f)) for f in _SKILL_ARRAYS}
        arrays |= {f"{j}/emissions.{f}": np.asarray(getattr(sk.emissions, f)) for f in sk.emissions._fields}
        arrays |= {f"{j}/side_fraction": np.asarray(model.side_fraction[j]),
                   f"{j}/log_likelihood": np.asarray(model.log_likelihood[j])}
        statics.append({"frame_names": list(sk.frame_names), "start_states": list(sk.start_states),
                        "end_states": list(sk.end_states), "max_duration": int(sk.max_duration)})
    meta = {"format": MODEL_FORMAT, "scene": model.scene, "frame_names": list(model.frame_names), "skills": statics}
    return savez_atomic(path, {"meta": np.asarray(json.dumps(meta)), **arrays})


def load_model(path: str | Path) -> SceneModel:
    """Read skills written by `save_model`.

    Raises:
      ValueError: a missing, truncated or foreign file, another format version, or arrays whose
        shapes disagree with the skill's number of states (the file names what is wrong).
    """
    import json

    from envs.data import load_npz
    from hsmm import learn, tpgmm

    data = load_npz(path, "skills")
    try:
        meta = json.loads(str(data.pop("meta")))
        if meta.get("format") != MODEL_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, expected {MODEL_FORMAT}")
        check_scene(meta["scene"])
        skills, side, lls = [], [], []
        for j, st in enumerate(meta["skills"]):
            em = tpgmm.TPGMMParams(*(jnp.asarray(data[f"{j}/emissions.{f}"]) for f in tpgmm.TPGMMParams._fields))
            sk = learn.Skill(em, *(jnp.asarray(data[f"{j}/{f}"]) for f in _SKILL_ARRAYS),
                             frame_names=tuple(st["frame_names"]), start_states=tuple(st["start_states"]),
                             end_states=tuple(st["end_states"]), max_duration=int(st["max_duration"]))
            k, p = sk.n_states, len(sk.frame_names)
            want = {"log_trans": (k, k), "emissions.means": (k, p), "emissions.covs": (k, p), "side_fraction": (k,)}
            got = {"log_trans": sk.log_trans.shape, "emissions.means": em.means.shape[:2],
                   "emissions.covs": em.covs.shape[:2], "side_fraction": data[f"{j}/side_fraction"].shape}
            bad = [f"{n} {got[n]} (expected {w})" for n, w in want.items() if tuple(got[n]) != w]
            if bad or not all(bool(jnp.all(jnp.isfinite(a))) for a in (em.means, em.covs)):
                raise ValueError(f"skill {j}: " + (", ".join(bad) or "non-finite emission means or covariances"))
            skills.append(sk)
            side.append(data[f"{j}/side_fraction"])
            lls.append(data[f"{j}/log_likelihood"])
        if len(skills) != len(SKILL_NAMES):
            raise ValueError(f"{len(skills)} skills, expected {len(SKILL_NAMES)} ({SKILL_NAMES})")
        return SceneModel(meta["scene"], tuple(skills), tuple(side), tuple(lls), tuple(meta["frame_names"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a readable skills file ({type(e).__name__}: {e})") from None


def _side_fraction(skill, xs, ls, frames, modes) -> np.ndarray:
    from hsmm import learn, tpgmm

    x_local = tpgmm.local_data(jnp.asarray(xs), frames)
    ll = jax.vmap(lambda x: learn.demo_log_lik(skill.emissions, x))(x_local)  # [N, T, K]
    k = np.asarray(jnp.argmax(ll, -1))
    valid = np.arange(xs.shape[1])[None] < ls[:, None]
    K = skill.n_states
    side = np.zeros(K)
    tot = np.zeros(K)
    np.add.at(tot, k[valid], 1.0)
    np.add.at(side, k[valid], np.broadcast_to((modes == SIDE)[:, None], k.shape)[valid].astype(float))
    return np.where(tot > 0, side / np.maximum(tot, 1), 0.5)


# --------------------------------------------------------------------------- planning and execution


class ScenePlan(NamedTuple):
    """Plans for a batch of episodes (B episodes, H = env horizon).

    Fields:
      path: [B, T, 5] the LQT task-space path (position, gripper, rotation progress), T the plan horizon.
      states: [B, T] super-states (cascade indices) of the plan.
      skill: [B, T] skill index of each step.
      mode: [B] int32 grasp mode read off the plan (0 above, 1 side).
      actions: [B, H, 8] joint targets (IK) + gripper command per control step (the plan's last
        row repeated after its end).
      ik_pos: [B, H, 3] FK of the joint targets (where the replayed targets put the end-effector).
    """

    path: jax.Array
    states: jax.Array
    skill: jax.Array
    mode: jax.Array
    actions: jax.Array
    ik_pos: jax.Array


def plan_horizon(model: SceneModel) -> int:
    """T = sum of the skills' mean demonstration lengths (steps)."""
    return int(round(sum(float(s.mean_length) for s in model.skills)))


def _task_frames(frame_names, frames_A, frames_b):
    fr = frames5(frames_A, frames_b)
    return {n: (fr.A[p], fr.b[p]) for p, n in enumerate(frame_names)}


def _plan_one(skills, side_fraction, casc, frames_A, frames_b, q0, block_pos, block_yaw, *, method, horizon,
              env_horizon, lqt_r, dt, frame_names, horizons):
    from envs import expert, sawyer
    from hsmm import lqt, sequence

    kin = sawyer.default_kinematics()
    ee0, rot0 = sawyer.fk(kin, q0)
    start = jnp.concatenate([ee0, jnp.zeros(2, ee0.dtype)])
    tf = _task_frames(frame_names, frames_A, frames_b)
    # side-grasp share of each super-state (cascade indices; the failure state 0.5)
    frac = jnp.concatenate([*side_fraction, jnp.full((1,), 0.5, ee0.dtype)]).astype(ee0.dtype)
    if method == "plan":
        # one plan per grasp mode over the states that mode's data explains, the more probable kept:
        # a free plan may grasp from above and retreat sideways (or the reverse)
        goal = jnp.concatenate([ee0, jnp.array([0.0, 1.0], ee0.dtype)])
        above, side = (sequence.plan(casc, tf, start, goal, horizon, goal_dims=(3, 4), end_in_final=True,
                                     allowed=ok) for ok in (frac <= 1 - MODE_SHARE, frac >= MODE_SHARE))
        mode = (side.log_prob > above.log_prob).astype(jnp.int32)
        pl = jax.tree.map(lambda a, b: jnp.where(mode == SIDE, b, a), above, side)
    else:
        pl = sequence.independent(skills, tf, start, list(horizons))
        # grasp mode: the side-grasp share of the reproduced reach states
        score = jnp.sum(jnp.where(pl.skill == 0, frac[jnp.clip(pl.states, 0, frac.shape[0] - 1)] - 0.5, 0.0))
        mode = (score > 0).astype(jnp.int32)
    x0 = jnp.concatenate([start, jnp.zeros(D_DATA, start.dtype)])
    y = lqt.track(pl.means, pl.covs, x0, order=2, dt=dt, r=lqt_r).y
    # the executed path over the env horizon: the plan, then its last point held
    idx = jnp.minimum(jnp.arange(env_horizon), y.shape[0] - 1)
    yh = y[idx]
    rg = expert.grasp_rotation(mode, block_pos, block_yaw)
    rots = jax.vmap(lambda a: expert.slerp(rot0, rg, a))(jnp.clip(yh[:, 4], 0.0, 1.0))
    q = sawyer.ik_path(kin, yh[:, :3], rots, q0)
    grip = jnp.clip(yh[:, 3], 0.0, 1.0)
    actions = jnp.concatenate([q, grip[:, None]], axis=1).astype(jnp.float32)
    ik_pos = jax.vmap(lambda x: sawyer.fk(kin, x)[0])(q)
    return ScenePlan(y, pl.states, pl.skill, mode, actions, ik_pos)


@functools.partial(jax.jit, static_argnames=("method", "horizon", "env_horizon", "lqt_r", "dt", "frame_names",
                                             "horizons"))
def _plan_kernel(skills, side_fraction, casc, frames_A, frames_b, q0, block_pos, block_yaw, **static):
    one = functools.partial(_plan_one, skills, side_fraction, casc, **static)
    return jax.vmap(one)(frames_A, frames_b, q0, block_pos, block_yaw)


def plan_batch(model: SceneModel, env, init: dict, method: str = "plan", *, alpha: float = 1.0,
               lqt_r: float = 1e-2) -> ScenePlan:
    """Plans for a batch of reset states (`initial_conditions`), under one jit(vmap).

    method "plan": cascade (KL transitions, `alpha`) + modified Viterbi to the goal;
    "independent": each skill's forward-variable reproduction, skill after skill.
    """
    from hsmm import sequence

    if method not in ("plan", "independent"):
        raise ValueError(f"method: expected 'plan' or 'independent', got {method!r}")
    casc = sequence.cascade(model.skills, alpha)
    side = tuple(jnp.asarray(f, jnp.float32) for f in model.side_fraction)
    return _plan_kernel(model.skills, side, casc, init["frames_A"], init["frames_b"], init["qpos"],
                        init["block_pos"], init["block_yaw"], method=method, horizon=plan_horizon(model),
                        env_horizon=int(env.config.horizon), lqt_r=float(lqt_r), dt=float(env.config.ctrl_dt),
                        frame_names=tuple(model.frame_names),
                        horizons=tuple(int(round(float(s.mean_length))) for s in model.skills))


@functools.lru_cache(maxsize=8)
def _compiled_reset(env):
    def one(key):
        s = env.reset(key)
        return {"frames_A": s.info["frames_A"], "frames_b": s.info["frames_b"], "qpos": s.obs["qpos"],
                "block_pos": s.info["block_pos0"], "block_yaw": s.info["block_yaw0"], "phi": s.obs["phi"],
                "ee_pos": s.obs["ee_pos"]}

    return jax.jit(jax.vmap(one))


def initial_conditions(env, reset_keys) -> dict:
    """What the planner sees at reset, per episode: frames_A [B, P, 3, 3], frames_b [B, P, 3],
    qpos [B, 7], block_pos [B, 3], block_yaw [B], phi [B, 6], ee_pos [B, 3]."""
    return _compiled_reset(env)(reset_keys)


# --- the open-loop replay policy


def _replay_init(params, obs, key):
    return jnp.zeros((), jnp.int32)


def _replay_apply(params, obs, t, key):
    acts = params["actions"]
    return acts[jnp.minimum(t, acts.shape[0] - 1)], t + 1


def replay_policy():
    """Policy replaying params["actions"] [H, 8] open loop: action_t = actions[min(t, H-1)]; carry = t.

    Equal calls give equal (hashable) Policies, so compiled rollouts are reused.
    """
    from envs import Policy

    return Policy(_replay_init, _replay_apply)


class Episodes(NamedTuple):
    """Outcome of a batch of episodes (B episodes, H steps).

    Fields:
      success: [B] bool, the scene's success test after the last step.
      final_dist: [B] ||block - goal|| after the last step (m); the goal is the target
        (pick_place) or the top of the base block, one block height above its centre (stack).
      action: [B, H, 8] the actions applied.
      ee_pos: [B, H, 3] the end-effector position after each step.
    """

    success: jax.Array
    final_dist: jax.Array
    action: jax.Array
    ee_pos: jax.Array


def block_distance(scene: str, phi: jax.Array) -> jax.Array:
    """Distance of the (moved) block to its goal from phi = (block [3], target or base [3])."""
    from envs import sawyer

    goal = phi[3:6] if scene == "pick_place" else phi[3:6] + jnp.array([0.0, 0.0, 2 * sawyer.BLOCK_HALF])
    return jnp.linalg.norm(phi[:3] - goal)


@functools.lru_cache(maxsize=8)
def _compiled_episodes(env, policy, horizon: int):
    def one(params, key):
        state = env.reset(key)
        carry = policy.init(params, state.obs, jax.random.fold_in(key, 1))

        def body(c, k):
            s, pc = c
            a, pc = policy.apply(params, s.obs, pc, k)
            a = jnp.asarray(a, jnp.float32)
            nxt = env.step(s, a)
            return (nxt, pc), (a, nxt.obs["ee_pos"])

        (final, _), (act, ee) = jax.lax.scan(body, (state, carry), jax.random.split(jax.random.fold_in(key, 2),
                                                                                    horizon))
        return Episodes(final.metrics["success"], block_distance(env.name, final.obs["phi"]), act, ee)

    return jax.jit(jax.vmap(one))


def run_episodes(env, policy, params, reset_keys, horizon: int | None = None) -> Episodes:
    """Execute a batch of episodes from explicit reset keys: jit(vmap(reset(key_i) + lax.scan(step))).

    Unlike `envs.rollout` (one params for the whole batch, reset keys derived from one key), each
    episode i resets with `reset_keys[i]` exactly and gets its own params (leading axis B), so that
    plans made from `initial_conditions(env, reset_keys)` are replayed in the same episodes.
    """
    horizon = int(env.config.horizon if horizon is None else horizon)
    n = int(reset_keys.shape[0])
    if n < 1 or horizon < 1:
        raise ValueError(f"reset_keys, horizon: expected >= 1 episodes and steps, got {n}, {horizon}")
    if env.impl == "warp" and n * env.contacts_per_env > env.naconmax:
        raise ValueError(f"reset_keys: {n} envs need naconmax >= {n * env.contacts_per_env}, the env has "
                         f"{env.naconmax} (make it with max_batch >= {n})")
    return _compiled_episodes(env, policy, horizon)(params, reset_keys)


def expert_actions(env, reset_keys, key: jax.Array) -> jax.Array:
    """The scripted expert's joint targets + gripper [B, H, 8] for the episodes of `reset_keys`."""
    from envs import expert, sawyer

    c = expert.ExpertConfig()

    def one(k_reset, k_mode):
        state = env.reset(k_reset)
        plan, _ = expert.plan_for(env, state, k_mode, c)
        q = sawyer.ik_path(env.kin, plan.pos, plan.rot, state.obs["qpos"])
        return jnp.concatenate([q, plan.grip[:, None]], axis=1).astype(jnp.float32)

    return jax.jit(jax.vmap(one))(reset_keys, jax.random.split(key, reset_keys.shape[0]))


class Evaluation(NamedTuple):
    """Per-episode results of `evaluate` (n episodes).

    Fields:
      success: [n] bool.  final_dist: [n] block-to-goal distance (m).  mode: [n] planned grasp mode
      (-1 for the expert).  ee_pos: [n_keep, H, 3] end-effector paths of the first episodes.
      path: [n_keep, T, 5] their planned task-space paths (empty for the expert).
    """

    success: np.ndarray
    final_dist: np.ndarray
    mode: np.ndarray
    ee_pos: np.ndarray
    path: np.ndarray


def evaluate(env, model: SceneModel | None, reset_keys, method: str = "plan", *, batch: int = 64,
             alpha: float = 1.0, lqt_r: float = 1e-2, n_keep: int = 4, progress=None) -> Evaluation:
    """Plan and execute `method` ("plan", "independent" or "expert") in the episodes of `reset_keys`.

    For each chunk of `batch` keys: read the reset states (`initial_conditions`), plan
    (`plan_batch`, or the expert's plan), then replay the joint targets open loop
    (`run_episodes` with `replay_policy`). The episode i is `env.reset(reset_keys[i])`, so another
    method given the same keys (e.g. `jax.random.split(jax.random.key(seed), n)`) sees the same
    object and target poses.

    Args:
      env: a pick_place or stack env made with max_batch >= batch (Warp contact buffer).
      model: the learned skills (unused for "expert").
      reset_keys: [n] PRNG keys.
      progress: optional callable(done_episodes) after each chunk.
    Returns:
      Evaluation with per-episode success and final distance.
    """
    if method not in ("plan", "independent", "expert"):
        raise ValueError(f"method: expected 'plan', 'independent' or 'expert', got {method!r}")
    if env.name not in SCENES:
        raise ValueError(f"env: expected a {SCENES} scene, got {env.name!r}")
    n = int(reset_keys.shape[0])
    if n < 1:
        raise ValueError(f"reset_keys: expected >= 1 keys, got {n}")
    if model is None and method != "expert":
        raise ValueError(f"model: method {method!r} needs the learned skills, got None")
    succ, dist, modes, ees, paths = [], [], [], [], []
    for lo in range(0, n, batch):
        keys = reset_keys[lo:lo + batch]
        m = keys.shape[0]
        if m < batch and n > batch:  # pad the last chunk to the compiled batch size (repeat keys, drop results)
            keys = jnp.concatenate([keys, reset_keys[:batch - m]])
        if method == "expert":
            acts = expert_actions(env, keys, jax.random.fold_in(jax.random.key(12345), lo))
            mode = np.full(keys.shape[0], -1)
            path = np.zeros((0,))
        else:
            init = jax.block_until_ready(initial_conditions(env, keys))
            pl = jax.block_until_ready(plan_batch(model, env, init, method, alpha=alpha, lqt_r=lqt_r))
            acts, mode, path = pl.actions, np.asarray(pl.mode), np.asarray(pl.path)
        ep = jax.block_until_ready(run_episodes(env, replay_policy(), {"actions": jax.block_until_ready(acts)}, keys))
        succ.append(np.asarray(ep.success)[:m])
        dist.append(np.asarray(ep.final_dist)[:m])
        modes.append(mode[:m])
        if sum(len(e) for e in ees) < n_keep:
            ees.append(np.asarray(ep.ee_pos[:n_keep]))
            if path.size:
                paths.append(path[:n_keep])
        if progress is not None:
            progress(min(lo + batch, n))
    ee = np.concatenate(ees)[:n_keep]
    return Evaluation(np.concatenate(succ), np.concatenate(dist), np.concatenate(modes), ee,
                      np.concatenate(paths)[:n_keep] if paths else np.zeros((0,)))


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of k / n (`experiments.armdn_paper.wilson_interval`); (0, 1) for n = 0."""
    from experiments.armdn_paper import wilson_interval

    return (0.0, 1.0) if n <= 0 else wilson_interval(k, n, z)


def summarize(ev: Evaluation) -> dict[str, Any]:
    n = len(ev.success)
    k = int(np.sum(ev.success))
    lo, hi = wilson(k, n)
    d = ev.final_dist
    out = {"episodes": n, "successes": k, "success_rate": k / n, "success_ci95": [lo, hi],
           "final_dist_mean": float(np.mean(d)), "final_dist_median": float(np.median(d)),
           "final_dist_p90": float(np.quantile(d, 0.9))}
    if np.all(ev.mode >= 0):
        out["side_grasp_fraction"] = float(np.mean(ev.mode == SIDE))
        out["success_by_mode"] = {m: (float(np.mean(ev.success[ev.mode == i])) if np.any(ev.mode == i) else None)
                                  for i, m in ((ABOVE, "above"), (SIDE, "side"))}
    return out


# --------------------------------------------------------------------------- plot


def plot_paths(out: Path, scene: str, init: dict, evals: dict[str, Evaluation], n: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"plan": ("tab:blue", "-"), "independent": ("tab:red", "--"), "expert": ("0.3", ":")}
    n = min(n, *(len(e.ee_pos) for e in evals.values()))
    fig, axes = plt.subplots(2, n, figsize=(4 * n, 7.5), squeeze=False)
    for i in range(n):
        blk = np.asarray(init["block_pos"][i])
        tgt = np.asarray(init["phi"][i, 3:6])
        for row, (a, b, lab) in enumerate(((0, 1, "y"), (0, 2, "z"))):
            ax = axes[row, i]
            for name, ev in evals.items():
                c, ls = styles[name]
                p = ev.ee_pos[i]
                extra = f" ({'side' if ev.mode[i] == SIDE else 'above'})" if ev.mode[i] >= 0 else ""
                ax.plot(p[:, a], p[:, b], ls, color=c, lw=1.5, label=f"{name}{extra}")
            ax.plot(blk[a], blk[b], "s", color="tab:blue", ms=8, label="block")
            ax.plot(tgt[a], tgt[b], "*", color="tab:green", ms=12, label="target" if scene == "pick_place" else "base")
            ax.set_xlabel("x (m)")
            ax.set_ylabel(f"{lab} (m)")
            ax.set_aspect("equal")
            if row == 0:
                ok = ", ".join(f"{k} {'ok' if bool(v.success[i]) else 'fail'}" for k, v in evals.items())
                ax.set_title(f"episode {i}: {ok}", fontsize=8)
            if i == 0:
                ax.legend(fontsize=6)
    fig.suptitle(f"{scene}: executed gripper paths, top view (upper) and side view (lower)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------- the experiment


def make_env(scene: str, batch: int, backend: str = "auto", goal_change_prob: float = 0.0):
    import envs

    return envs.make(check_scene(scene), impl=backend, max_batch=int(batch), goal_change_prob=goal_change_prob)


def run_scene(config: Config, scene: str, out: Path, bar=None) -> dict[str, Any]:
    path = {"pick_place": config.pick_place_demos, "stack": config.stack_demos}[scene]
    t0 = time.perf_counter()
    demos = load_demos(scene, path, config.n_demos, config.demo_seed)
    t_demos = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = learn_skills(scene, demos, config.n_states, n_iter=config.n_iter, n_init=config.n_init, reg=config.reg,
                         key=jax.random.key(config.demo_seed))
    t_learn = time.perf_counter() - t0
    skills_path = save_model(out / f"skills_{scene}.npz", model)  # reusable: load_model, the closed-loop benchmark
    env = make_env(scene, config.batch, config.backend, config.goal_change_prob)
    keys = jax.random.split(jax.random.key(config.seed), config.n_episodes)
    evals, secs = {}, {}
    runs = [("plan", keys), ("independent", keys)]
    if config.n_expert > 0:
        runs.append(("expert", keys[:config.n_expert]))
    for method, ks in runs:
        task = bar.add_task(f"{scene}: {method}", total=len(ks)) if bar is not None else None
        t0 = time.perf_counter()
        evals[method] = evaluate(env, model, ks, method, batch=config.batch, alpha=config.alpha,
                                 lqt_r=config.lqt_r, n_keep=config.n_plot,
                                 progress=(lambda k, t=task: bar.update(t, completed=k)) if bar else None)
        secs[method] = time.perf_counter() - t0
    init = initial_conditions(env, keys[:config.n_plot])
    png = plot_paths(out / f"{scene}_paths.png", scene, init, evals, config.n_plot)
    n_same = min(config.n_expert, config.n_episodes)
    res = {
        "demos": {"source": path or f"generated (seed {config.demo_seed})", "n": int(len(demos.lengths)),
                  "grasp_modes": {str(m): int(c) for m, c in zip(*np.unique(demos.grasp_mode, return_counts=True))},
                  "seconds": t_demos},
        "skills": {name: {"frames": list(s.frame_names), "n_states": s.n_states, "start_states": list(s.start_states),
                          "end_states": list(s.end_states), "mean_length": float(s.mean_length),
                          "side_fraction": np.round(model.side_fraction[j], 3).tolist(),
                          "em_log_likelihood_first_last": [float(model.log_likelihood[j][0]),
                                                           float(model.log_likelihood[j][-1])]}
                   for j, (name, s) in enumerate(zip(SKILL_NAMES, model.skills))},
        "learn_seconds": t_learn, "plan_horizon": plan_horizon(model), "env_horizon": int(env.config.horizon),
        "backend": env.impl, "eval_seconds": secs,
        **{method: summarize(ev) for method, ev in evals.items()},
        "plan_closer_than_independent": bool(np.mean(evals["plan"].final_dist) < np.mean(evals["independent"].final_dist)),
        "plot": str(png), "skills_file": str(skills_path),
    }
    if "expert" in evals:
        res["plan_on_expert_episodes"] = summarize(Evaluation(evals["plan"].success[:n_same],
                                                              evals["plan"].final_dist[:n_same],
                                                              evals["plan"].mode[:n_same], np.zeros(0), np.zeros(0)))
    return res


def run(config: Config) -> dict[str, Any]:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from experiments.runs import write_json_atomic

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    console = Console()
    results: dict[str, Any] = {"config": dataclasses.asdict(config), "device": jax.devices()[0].device_kind,
                               "jax_backend": jax.default_backend(), "reset_keys":
                               f"jax.random.split(jax.random.key({config.seed}), {config.n_episodes})"}
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console) as bar:
        for scene in config.scenes:
            console.print(f"{scene}: demonstrations and skills ...")
            results[scene] = run_scene(config, scene, out, bar)
            results["seconds"] = time.perf_counter() - t0
            path = write_json_atomic(out / "results.json", results)  # after each scene
    table = Table(title="TP-HSMM skills in the MJX scenes (success, 95% Wilson CI; mean final block distance)")
    for col in ("scene", "method", "episodes", "success", "95% CI", "final dist (m)"):
        table.add_column(col)
    for scene in config.scenes:
        for method in ("plan", "independent", "expert"):
            if method in results[scene]:
                m = results[scene][method]
                table.add_row(scene, method, str(m["episodes"]), f"{m['success_rate']:.1%}",
                              f"[{m['success_ci95'][0]:.1%}, {m['success_ci95'][1]:.1%}]", f"{m['final_dist_mean']:.4f}")
    console.print(table)
    console.print(f"wrote {path} and the plots in {out}")
    return results


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """`python -m experiments.hsmm_scenes [flags]` (the same flags as the subcommand)."""
    import argparse

    from experiments.cli import add_config_arguments, config_from_args

    parser = argparse.ArgumentParser(prog="python -m experiments.hsmm_scenes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(parser, Config)
    return run(config_from_args(Config, parser.parse_args(argv)))


if __name__ == "__main__":
    main()
