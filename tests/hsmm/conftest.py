"""Fixtures of the scene-pipeline tests (`hsmm.scenes`, `hsmm.scene_planner`, `hsmm.scene_replan`)."""

from pathlib import Path

import jax
import mujoco
import pytest

from hsmm import scene_planner, scene_replan, scenes

EXAMPLE = Path(__file__).resolve().parents[2] / "experiments" / "results" / "envs" / "pick_place_example.npz"


@pytest.fixture(scope="session")
def example_path() -> Path:
    """The committed pick_place dataset (4 demonstrations)."""
    return EXAMPLE


@pytest.fixture(scope="session")
def tiny():
    """4 committed pick_place demos, small skills, 2 fresh episodes (a seed the demos did not use)."""
    demos = scenes.load_demos("pick_place", EXAMPLE, n=4)
    model = scenes.learn_skills("pick_place", demos, (4, 2, 3, 2, 3), n_iter=5, n_init=1)
    env = scene_planner.make_env("pick_place", batch=2)
    keys = jax.random.split(jax.random.key(7), 2)
    init = scene_planner.initial_conditions(env, keys)
    plan = scene_planner.plan_batch(model, env, init, "plan")
    episodes = scene_planner.replay(env, plan.actions, keys)
    return dict(demos=demos, model=model, env=env, keys=keys, init=init, plan=plan, episodes=episodes)


@pytest.fixture(scope="session")
def c_mujoco_ee():
    """End-effector site position for arm joints q [7] by C MuJoCo's mj_kinematics (independent of envs.sawyer.fk)."""

    def ee(env, q):
        m = env.mj_model
        d = mujoco.MjData(m)
        d.qpos[env.arm_qadr] = q
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[env.ee_site].copy()

    return ee


@pytest.fixture(scope="session")
def moved(tiny):
    """The tiny skills in 4 episodes of the paper protocol (preset block, top grasps, target moved
    when the block is lifted 2 cm), goal_change_prob 0.5 so that episode 0 keeps its target and
    episodes 1-3 see it move; executed with replanning and, for comparison, without."""
    env = scene_planner.make_env("pick_place", batch=4, backend="warp", goal_change_prob=0.5, protocol="paper")
    keys = jax.random.split(jax.random.key(3), 8)[3:7]
    init = scene_planner.initial_conditions(env, keys)
    plan = scene_planner.plan_batch(tiny["model"], env, init, "plan")
    replanned = scene_replan.run_replanned(env, tiny["model"], plan, init, keys)
    plain = scene_planner.replay(env, plan.actions, keys)
    reset = jax.jit(jax.vmap(env.reset))(keys)
    return dict(env=env, keys=keys, init=init, plan=plan, replanned=replanned, plain=plain, reset=reset)
