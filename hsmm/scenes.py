"""TP-HSMM skills of the MJX Sawyer scenes (pick_place, stack) learned from demonstrations.

The skill learning of "Fast Learning and Sequencing of Object-centric Manipulation Skills"
(Rozo, Guo et al.) in the scenes of `envs`:

* Task space. A demonstration step is the point xi = (p [3], g, s): p the commanded
  end-effector position (FK of the joint targets), g the gripper command, s in [0, 1] the
  progress of the wrist rotation from the home orientation R_0 to the grasp orientation R_g
  (s = angle(R_0, R) / angle(R_0, R_g), both read off the demonstration); `task_space`.
* Grasp orientation. Per grasp mode, the end-effector rotation at the grasp seen from the
  object's frame, R_rel = A_obj^T R_g, is the same for every block pose; it is learned from the
  demonstrations of that mode (`grasp_rotations`: a robust mean over them) and gives the grasp
  orientation at new task parameters, R_g = A_obj R_rel, and the wrist R(s) = slerp(R_0, R_g, s).
* Frames. (A_p, b_p) from the demonstrations' frames_A / frames_b act on p and leave (g, s)
  unchanged (`frames5`). Besides the scene's frames (world, object, target), GRASP_FRAME is the
  grasp orientation at the target's origin, (A, b) = (R_g, b_target) (`frames_by_name`): seen
  from it, the hand's way out of a release is one path whichever face of the block it grasped.
  Each skill sees some of them (`skill_frames`): reach, grasp: (world, object); transport:
  (object, target); place: (target); release: (target, grasp).
* Segmentation. The expert's phase labels (reach, grasp, transport, place, release) cut every
  demonstration into one segment per skill (`segment`).
* Learning. Each skill is a TP-HSMM fitted to its segments only (`hsmm.learn.fit`, k-means
  initialisation with restarts); `learn_skills` returns a `SceneModel`. The grasp has two modes
  (from above, from the side): one reach and one release skill hold both modes (their paths
  differ: descent from above or from the side, retreat up or back), and the grasp skill's two
  modes lie 6 mm apart in position; each state is labelled by the share of each mode's
  demonstrations that enter it (`SceneModel.mode_visits`), from which `mode_states` gives the
  states the planner (`hsmm.scene_planner`) may use to keep a plan in the mode the task asks for.
* Skill files. `save_model` / `load_model`: one .npz of arrays (no pickles) with a JSON `meta`.

Planning, execution and evaluation of the learned skills in scene episodes:
`hsmm.scene_planner`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import data, expert, sawyer
from envs.core import ABOVE, MANIPULATION, SIDE
from envs.expert import PHASE_NAMES
from hsmm import gaussian, learn, tpgmm
from lfd_common import geometry
from lfd_common.io import savez_atomic

D_DATA = 5  # (x, y, z, gripper, rotation progress)
MODE_SHARE = 0.25  # a grasp mode often enters a state when at least this share of its demonstrations do
N_DEMOS = 50  # demonstrations per scene the skills are learned from by default (a handful, the method's setting)
MAX_DEMOS = 500  # and at most (the largest budget of the experiments, armdn's too)
INLIER_ANGLE = 0.25  # rad: demonstrations' grasp rotations this close to their medoid enter its mean
GRASP_FRAME = "grasp"  # the grasp orientation R_g at the target's origin (`frames_by_name`)


def check_scene(scene: str) -> str:
    """Return `scene` if it is one of MANIPULATION; ValueError naming `scene` otherwise."""
    if scene not in MANIPULATION:
        raise ValueError(f"scene: expected one of {MANIPULATION}, got {scene!r}")
    return scene


def check_n_demos(n: int) -> int:
    """Return `n` as int if it lies in 1..MAX_DEMOS; ValueError naming `n` otherwise."""
    if not 1 <= int(n) <= MAX_DEMOS:
        raise ValueError(f"n: expected 1..{MAX_DEMOS} demonstrations, got {n}")
    return int(n)


# --------------------------------------------------------------------------- demonstrations


def load_demos(scene: str, path: str | Path, n: int = N_DEMOS) -> data.Demos:
    """The first n demonstrations of the scene's dataset at `path` (`envs.data.load`).

    Raises:
      ValueError: unknown scene, n outside 1..MAX_DEMOS, a missing / invalid file, a dataset of another
        scene or with fewer than n demonstrations.
    """
    check_scene(scene)
    n = check_n_demos(n)
    demos = data.load(path)
    if str(demos.task) != scene:
        raise ValueError(f"{path}: expected a {scene} dataset, got task {str(demos.task)!r}")
    if len(demos.lengths) < n:
        raise ValueError(f"{path}: expected at least {n} demonstrations, got {len(demos.lengths)}")
    return data.select(demos, slice(0, n))


def task_space(demos: data.Demos) -> np.ndarray:
    """World data xi_t = (FK position of the joint targets [3], gripper command, rotation progress s) [N, T, 5].

    s_t = angle(R_0, R_t) / angle(R_0, R_g) (clipped to [0, 1]), R_t the FK rotation of the
    targets, R_0 the first, R_g the one at the first grasp-phase step: the fraction of the slerp
    from the home orientation to the grasp orientation (the expert's rotation profile).
    """
    kin = sawyer.default_kinematics()
    q = jnp.asarray(demos.action[..., :7])
    pos, rot = jax.vmap(jax.vmap(lambda x: sawyer.fk(kin, x)))(q)
    phase = np.asarray(demos.phase)
    first_grasp = np.argmax(phase == 1, axis=1)
    rg = rot[jnp.arange(q.shape[0]), first_grasp]
    r0 = rot[:, 0]
    ang = jax.vmap(jax.vmap(geometry.rotation_angle, (None, 0)))(r0, rot)
    total = jax.vmap(geometry.rotation_angle)(r0, rg)
    s = jnp.clip(ang / jnp.maximum(total, 1e-6)[:, None], 0.0, 1.0)
    return np.concatenate([np.asarray(pos), np.asarray(demos.action[..., 7:8]), np.asarray(s)[..., None]],
                          axis=-1).astype(np.float32)


def _project_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation nearest m [3, 3] in the Frobenius norm (SVD, det +1)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def demo_grasp_rotations(demos: data.Demos) -> np.ndarray:
    """[N, 3, 3] R_g of each demonstration: the FK rotation of its joint targets at its first
    grasp-phase step (the hand keeps it through transport, place and release)."""
    kin = sawyer.default_kinematics()
    first_grasp = np.argmax(np.asarray(demos.phase) == 1, axis=1)
    q = jnp.asarray(np.asarray(demos.action)[np.arange(len(demos.lengths)), first_grasp, :7])
    return np.asarray(jax.vmap(lambda x: sawyer.fk(kin, x)[1])(q), np.float64)


def grasp_rotations(demos: data.Demos) -> np.ndarray:
    """[2, 3, 3] the learned grasp orientation of each grasp mode (ABOVE, SIDE) in the object's frame.

    Per demonstration of a mode, R_rel = A_obj^T R_g: R_g the FK rotation of the joint targets at
    its first grasp-phase step, A_obj the rotation of its object frame (frame 1). Their mean: the
    medoid (least summed geodesic angle to the others), then the chordal mean of those within
    INLIER_ANGLE of it projected on SO(3), so that a demonstration grasping another face does not
    bend it. A mode without demonstrations gets the other mode's (a model without that mode's
    data has no states of it either).
    """
    rel = np.einsum("nji,njk->nik", np.asarray(demos.frames_A, np.float64)[:, 1], demo_grasp_rotations(demos))
    modes = np.asarray(demos.grasp_mode)
    out = {}
    for mode in (ABOVE, SIDE):
        r = rel[modes == mode]
        if len(r) == 0:
            continue
        cos = (np.einsum("aji,bji->ab", r, r) - 1.0) / 2.0  # (tr(R_a^T R_b) - 1) / 2
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        medoid = int(np.argmin(ang.sum(axis=1)))
        out[mode] = _project_rotation(r[ang[medoid] <= INLIER_ANGLE].mean(axis=0))
    if not out:
        raise ValueError("demos: no demonstration of either grasp mode (grasp_mode 0 or 1)")
    return np.stack([out.get(m, out.get(1 - m)) for m in (ABOVE, SIDE)]).astype(np.float32)


def skill_frames(scene: str) -> dict[str, tuple[str, ...]]:
    """Frame names of each skill (the scene's names: world, object, target; and GRASP_FRAME)."""
    world, obj, tgt = expert.frame_names(check_scene(scene))
    return {"reach": (world, obj), "grasp": (world, obj), "transport": (obj, tgt), "place": (tgt,),
            "release": (tgt, GRASP_FRAME)}


def frames_by_name(frame_names, frames_A, frames_b, grasp_rot) -> dict:
    """{name: (A [..., 3, 3], b [..., 3])}: the scene's frames (frames_A [..., P, 3, 3], frames_b
    [..., P, 3] in the order of frame_names: world, object, target) and GRASP_FRAME = (R_g, b_target),
    grasp_rot [..., 3, 3] the hand's grasp orientation R_g."""
    out = {str(n): (frames_A[..., p, :, :], frames_b[..., p, :]) for p, n in enumerate(frame_names)}
    out[GRASP_FRAME] = (grasp_rot, frames_b[..., 2, :])
    return out


def frames5(A3, b3) -> gaussian.Frames:
    """Frames over xi = (p, g, s) from position frames: A = blockdiag(A3, I_2), b = (b3, 0, 0)."""
    return gaussian.make_frames(A3, b3, n_extra=D_DATA - 3)


def segment(x: np.ndarray, phase: np.ndarray, lengths: np.ndarray, label: int):
    """The steps of each demo with phase == label, left-aligned and padded: ([N, T_j, d], lengths [N]).

    Raises:
      ValueError: a demo without that phase, or with it in more than one piece.
    """
    rows, lens = [], []
    for n in range(len(lengths)):
        idx = np.flatnonzero(phase[n, :lengths[n]] == label)
        if idx.size == 0 or np.any(np.diff(idx) != 1):
            raise ValueError(f"demos: demonstration {n} has phase {label} ({PHASE_NAMES[label]}) "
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
      skills: the 5 Skills in PHASE_NAMES order (frames `skill_frames(scene)`).
      mode_visits: per skill, [2, K_j] the fraction of each grasp mode's (ABOVE, SIDE)
        demonstrations that enter state k (`mode_visits`); the planner's states per mode are
        `mode_states` of it.
      log_likelihood: per skill, the EM log-likelihood trace [n_iter + 1].
      frame_names: the scene's frame names (world, object, target).
      grasp_rotation: [2, 3, 3] the grasp orientation of each mode in the object's frame
        (`grasp_rotations`).
    """

    scene: str
    skills: tuple
    mode_visits: tuple
    log_likelihood: tuple
    frame_names: tuple
    grasp_rotation: np.ndarray


def _phase_data(scene: str, demos: data.Demos) -> list[tuple[np.ndarray, np.ndarray, gaussian.Frames]]:
    """Per skill (PHASE_NAMES order): its phase's segments in task space ([N, T_j, 5], lengths [N],
    `segment`) and their task frames (`skill_frames`)."""
    x = task_space(demos)
    lengths, phase = np.asarray(demos.lengths), np.asarray(demos.phase)
    frames = frames_by_name(demos.frame_names, np.asarray(demos.frames_A, np.float32),
                            np.asarray(demos.frames_b, np.float32), demo_grasp_rotations(demos).astype(np.float32))
    out = []
    for j, name in enumerate(PHASE_NAMES):
        seen = skill_frames(scene)[name]
        out.append((*segment(x, phase, lengths, j),
                    frames5(np.stack([frames[f][0] for f in seen], axis=1), np.stack([frames[f][1] for f in seen], axis=1))))
    return out


def learn_skills(scene: str, demos: data.Demos, n_states=(10, 3, 6, 3, 6), *, n_iter: int = 30, n_init: int = 4,
                 reg: float = 1e-5, key: jax.Array | None = None) -> SceneModel:
    """Learn the 5 skills separately (each from its phase's segments only) with `hsmm.learn.fit`."""
    check_scene(scene)
    key = jax.random.key(0) if key is None else key
    names = tuple(str(n) for n in demos.frame_names)
    frames = skill_frames(scene)
    skills, lls = [], []
    for j, (name, (xs, ls, fr)) in enumerate(zip(PHASE_NAMES, _phase_data(scene, demos))):
        fit = learn.fit(xs, ls, fr, int(n_states[j]), frames[name], init="kmeans", n_iter=n_iter, n_init=n_init,
                        reg=reg, key=jax.random.fold_in(key, j), time_weight=1.0)
        skills.append(fit.skill)
        lls.append(np.asarray(fit.log_likelihood))
    model = SceneModel(scene, tuple(skills), (), tuple(lls), names, grasp_rotations(demos))
    return model._replace(mode_visits=mode_visits(model, demos))


def _hard_states(skill, xs, frames) -> np.ndarray:
    """[N, T] the state whose emission explains each step best (hard assignment)."""
    x_local = tpgmm.local_data(jnp.asarray(xs), frames)
    ll = jax.vmap(lambda x: learn.demo_log_lik(skill.emissions, x))(x_local)  # [N, T, K]
    return np.asarray(jnp.argmax(ll, -1))


def _assigned_states(model: SceneModel, demos: data.Demos):
    """Per skill: (its phase segments' hard states [N, T_j], their lengths [N])."""
    for skill, (xs, ls, fr) in zip(model.skills, _phase_data(model.scene, demos)):
        yield _hard_states(skill, xs, fr), ls


def mode_visits(model: SceneModel, demos: data.Demos) -> tuple[np.ndarray, ...]:
    """Per skill, [2, K_j]: the fraction of each grasp mode's (ABOVE, SIDE) demonstrations whose
    phase segment enters state k under the hard assignment by emission likelihood (NaN for a
    mode without demonstrations). A state every demonstration of both modes passes through (the
    home pose) has 1 in both rows, however long each mode stays in it."""
    modes = np.asarray(demos.grasp_mode)
    out = []
    for skill, (k, ls) in zip(model.skills, _assigned_states(model, demos)):
        entered = np.zeros((len(ls), skill.n_states), bool)
        for n, length in enumerate(ls):
            entered[n, k[n, :length]] = True
        out.append(np.stack([entered[modes == m].mean(0) if np.any(modes == m) else np.full(skill.n_states, np.nan)
                             for m in (ABOVE, SIDE)]))
    return tuple(out)


def side_step_share(model: SceneModel, demos: data.Demos) -> tuple[np.ndarray, ...]:
    """Per skill, [K_j]: the share of the steps assigned to state k (the hard assignment of
    `mode_visits`) that come from side-grasp demonstrations (0.5 for a state no step falls in).
    A diagnostic: a mode that lingers in a state both modes enter holds most of its steps."""
    side_demo = np.asarray(demos.grasp_mode) == SIDE
    out = []
    for skill, (k, ls) in zip(model.skills, _assigned_states(model, demos)):
        valid = np.arange(k.shape[1])[None] < ls[:, None]
        tot = np.bincount(k[valid], minlength=skill.n_states).astype(float)
        side = np.bincount(k[valid], weights=np.broadcast_to(side_demo[:, None], k.shape)[valid].astype(float),
                           minlength=skill.n_states)
        out.append(np.where(tot > 0, side / np.maximum(tot, 1), 0.5))
    return tuple(out)


def mode_states(visits: np.ndarray) -> np.ndarray:
    """[2, K] bool from `visits` [2, K] (`mode_visits`): grasp mode m may use state k unless its
    demonstrations seldom enter it (visits[m, k] < MODE_SHARE) while the other mode's often do.
    A state neither mode often enters stays open to both, and a mode alone in the demonstrations
    (the other's row NaN) may use every state."""
    often = np.nan_to_num(np.asarray(visits, float), nan=0.0) >= MODE_SHARE
    return often | ~often[::-1]


# --------------------------------------------------------------------------- skill files


_SKILL_ARRAYS = ("log_init", "log_trans", "dur_mean", "dur_std", "log_start", "log_end", "log_exit", "mean_length")
MODEL_FORMAT = 3  # the skill-file layout save_model writes (grasp rotations and mode visits included); load_model reads only it


def save_model(path: str | Path, model: SceneModel) -> Path:
    """Write the learned skills to `path` (.npz, no pickles) atomically (temporary file + rename):
    per skill j the arrays `j/<field>` (emissions, HSMM, mode visits, EM trace), the grasp
    rotations `grasp_rotation` and one JSON `meta` (scene, frame names, each skill's static fields)."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {str(path)!r}")
    check_scene(model.scene)
    arrays, statics = {}, []
    for j, sk in enumerate(model.skills):
        arrays |= {f"{j}/{f}": np.asarray(getattr(sk, f)) for f in _SKILL_ARRAYS}
        arrays |= {f"{j}/emissions.{f}": np.asarray(getattr(sk.emissions, f)) for f in sk.emissions._fields}
        arrays |= {f"{j}/mode_visits": np.asarray(model.mode_visits[j], float),
                   f"{j}/log_likelihood": np.asarray(model.log_likelihood[j])}
        statics.append({"frame_names": list(sk.frame_names), "start_states": list(sk.start_states),
                        "end_states": list(sk.end_states), "max_duration": int(sk.max_duration)})
    meta = {"format": MODEL_FORMAT, "scene": model.scene, "frame_names": list(model.frame_names), "skills": statics}
    arrays["grasp_rotation"] = np.asarray(model.grasp_rotation, np.float32)
    return savez_atomic(path, {"meta": np.asarray(json.dumps(meta)), **arrays})


def load_model(path: str | Path) -> SceneModel:
    """Read skills written by `save_model`.

    Raises:
      ValueError: a missing, truncated or foreign file, another format version, or arrays whose
        shapes disagree with the skill's number of states (the file names what is wrong).
    """
    arrays = data.load_npz(path, "skills")
    try:
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format") != MODEL_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, expected {MODEL_FORMAT}")
        check_scene(meta["scene"])
        skills, visits, lls = [], [], []
        for j, st in enumerate(meta["skills"]):
            em = tpgmm.TPGMMParams(*(jnp.asarray(arrays[f"{j}/emissions.{f}"]) for f in tpgmm.TPGMMParams._fields))
            sk = learn.Skill(em, *(jnp.asarray(arrays[f"{j}/{f}"]) for f in _SKILL_ARRAYS),
                             frame_names=tuple(st["frame_names"]), start_states=tuple(st["start_states"]),
                             end_states=tuple(st["end_states"]), max_duration=int(st["max_duration"]))
            k, p = sk.n_states, len(sk.frame_names)
            want = {"log_trans": (k, k), "emissions.means": (k, p), "emissions.covs": (k, p), "mode_visits": (2, k)}
            got = {"log_trans": sk.log_trans.shape, "emissions.means": em.means.shape[:2],
                   "emissions.covs": em.covs.shape[:2], "mode_visits": arrays[f"{j}/mode_visits"].shape}
            bad = [f"{n} {got[n]} (expected {w})" for n, w in want.items() if tuple(got[n]) != w]
            if bad or not all(bool(jnp.all(jnp.isfinite(a))) for a in (em.means, em.covs)):
                raise ValueError(f"skill {j}: " + (", ".join(bad) or "non-finite emission means or covariances"))
            skills.append(sk)
            visits.append(arrays[f"{j}/mode_visits"])
            lls.append(arrays[f"{j}/log_likelihood"])
        if len(skills) != len(PHASE_NAMES):
            raise ValueError(f"{len(skills)} skills, expected {len(PHASE_NAMES)} ({PHASE_NAMES})")
        rot = np.asarray(arrays["grasp_rotation"])
        if rot.shape != (2, 3, 3) or not np.all(np.isfinite(rot)):
            raise ValueError(f"grasp_rotation: expected finite [2, 3, 3], got shape {rot.shape}")
        return SceneModel(meta["scene"], tuple(skills), tuple(visits), tuple(lls), tuple(meta["frame_names"]), rot)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a readable skills file ({type(e).__name__}: {e})") from None
