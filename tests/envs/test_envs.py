"""Brax environments: shapes, reward terms, termination edges, goal resampling, bad input."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import envs
from tripod.envs.base import wrap_for_training
from tripod.robot.pose import Pose
from tripod.train.compat import device_put_replicated, patch_jax
from tripod.train.evaluate import evaluate_goals


@pytest.fixture(scope="module")
def walk():
    return envs.make("TripodWalk")


@pytest.fixture(scope="module")
def leg():
    return envs.make("TripodLeg", n_targets=16)


def _check_state(env, s):
    assert s.obs.shape == (env.observation_size,) and s.obs.dtype == jnp.float32
    assert s.done.dtype == jnp.float32 and s.reward.dtype == jnp.float32
    assert s.done.shape == () and s.reward.shape == ()


@pytest.mark.compile_bound
def test_leg_env_shapes_jit_eager_and_vmap_loop(leg):
    s0 = leg.reset(jax.random.PRNGKey(1))
    _check_state(leg, s0)
    a = jnp.array([0.3, -0.5, 0.9], jnp.float32)
    s1 = leg.step(s0, a)
    _check_state(leg, s1)
    assert set(s0.metrics) == set(s1.metrics)
    s1j = jax.jit(leg.step)(s0, a)
    np.testing.assert_allclose(s1j.obs, s1.obs, rtol=1e-5, atol=1e-4)
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    acts = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 3)), jnp.float32)
    sb = jax.jit(jax.vmap(leg.step))(jax.vmap(leg.reset)(keys), acts)
    for i in range(3):
        si = leg.step(leg.reset(keys[i]), acts[i])
        np.testing.assert_allclose(sb.obs[i], si.obs, rtol=1e-5, atol=1e-3)
        assert float(sb.reward[i]) == pytest.approx(float(si.reward), rel=1e-4, abs=1e-4)
    # the reward is −d/10 with d the tip–target distance
    d = float(s1.metrics["distance"])
    assert float(s1.reward) == pytest.approx(-d / 10.0, rel=1e-6)


def test_walk_reward_terms_match_a_hand_computation(walk):
    pose = Pose(position=jnp.array([10.0, 20.0, 0.0]), rotation=jnp.eye(3),
                rpy=jnp.deg2rad(jnp.array([5.0, -3.0, 30.0])),
                velocity=jnp.array([30.0, -40.0, 7.0]), angular_velocity=jnp.zeros(3))
    goal = jnp.array([50.0, -60.0])
    terms, d = walk._reward_terms(pose, goal)
    dist = math.hypot(40.0, 80.0)
    assert float(d) == pytest.approx(dist, rel=1e-6)
    assert float(terms["reward_distance"]) == pytest.approx(
        20.0 * (1 - math.log(1 + dist) / math.log(21.0)), rel=1e-5)
    assert float(terms["reward_roll"]) == pytest.approx(-5.0, rel=1e-5)
    assert float(terms["reward_pitch"]) == pytest.approx(-3.0, rel=1e-5)
    assert float(terms["reward_velocity"]) == pytest.approx(30.0 + 40.0, rel=1e-6)
    # within the success radius the distance term is positive, 20 at the goal
    terms0, _ = walk._reward_terms(pose, pose.position[:2])
    assert float(terms0["reward_distance"]) == pytest.approx(20.0)


@pytest.mark.compile_bound
def test_walk_shapes_termination_and_nan_guards(walk):
    s0 = walk.reset(jax.random.PRNGKey(0))
    _check_state(walk, s0)
    assert s0.obs.shape == (8,)
    step = jax.jit(walk.step)
    a = jnp.zeros(9, jnp.float32)
    s1 = step(s0, a)
    assert set(s0.metrics) == set(s1.metrics)
    assert float(s1.done) == 0.0
    # the observation is the study's: pose and goal
    np.testing.assert_allclose(s1.obs[6:8], s0.info["goal"])
    # success: goal at the robot → done, success
    here = walk.pose(s0.pipeline_state).position[:2]
    s_goal = s0.replace(info=dict(s0.info, goal=here + jnp.array([5.0, 0.0], jnp.float32)))
    r = step(s_goal, a)
    assert float(r.done) == 1.0 and float(r.metrics["success"]) == 1.0
    # failure edges: 40° of roll or pitch, 40 mm of height drop
    z0 = walk._z0

    def pose(roll=0.0, pitch=0.0, dz=0.0):
        return Pose(position=jnp.array([0.0, 0.0, z0 + dz]), rotation=jnp.eye(3),
                    rpy=jnp.deg2rad(jnp.array([roll, pitch, 0.0])), velocity=jnp.zeros(3),
                    angular_velocity=jnp.zeros(3))

    assert not bool(walk.fell(pose(39.9, -39.9, -39.9)))
    assert bool(walk.fell(pose(roll=-40.1))) and bool(walk.fell(pose(pitch=40.1)))
    assert bool(walk.fell(pose(dz=-40.1)))
    # a robot held 150 mm up and tilted 46° about x: done, fell, not success
    x0 = s0.pipeline_state.x
    c = x0.mean(0)
    rot = jnp.array([[1, 0, 0], [0, math.cos(0.8), -math.sin(0.8)],
                     [0, math.sin(0.8), math.cos(0.8)]], jnp.float32)
    x_t = (x0 - c) @ rot.T + c + jnp.array([0.0, 0.0, 150.0], jnp.float32)
    tilted = s0.replace(pipeline_state=s0.pipeline_state.replace(
        x=x_t, contact=jnp.zeros_like(x0)))
    r = step(tilted, a)
    assert float(r.done) == 1.0 and float(r.metrics["fell"]) == 1.0
    assert float(r.metrics["success"]) == 0.0
    # a NaN action is rejected (no NaN anywhere) and a diverged state ends the episode cleanly
    r = step(s0, jnp.full(9, jnp.nan, jnp.float32))
    assert bool(jnp.all(jnp.isfinite(r.obs))) and bool(jnp.isfinite(r.reward))
    bad = s0.replace(pipeline_state=s0.pipeline_state.replace(
        x=s0.pipeline_state.x.at[3, 0].set(jnp.nan)))
    r = step(bad, a)
    assert float(r.done) == 1.0 and bool(jnp.all(jnp.isfinite(r.obs)))
    assert bool(jnp.all(jnp.isfinite(r.pipeline_state.x)))


@pytest.mark.compile_bound
def test_goal_quadrant_weights_set_the_odds_of_each_quadrant_and_keep_the_ranges(walk):
    cls = type(walk)
    w = (1.0, 1.0, 1.0, 3.0)  # quadrant order: +x+y, -x+y, -x-y, +x-y
    env = cls(dataclasses.replace(walk.config, goal_quadrant_weights=w), scene=walk.scene)
    g = np.asarray(jax.vmap(env.sample_goal)(jax.random.split(jax.random.PRNGKey(0), 6000)))
    rel = g - np.asarray(walk._xy0)
    assert np.abs(rel).min() > 40.0 and np.abs(rel).max() < 100.0
    sx, sy = rel[:, 0] > 0, rel[:, 1] > 0
    frac = [np.mean(sx & sy), np.mean(~sx & sy), np.mean(~sx & ~sy), np.mean(sx & ~sy)]
    np.testing.assert_allclose(frac, np.asarray(w) / sum(w), atol=0.02)
    only = cls(dataclasses.replace(walk.config, goal_quadrant_weights=(0, 0, 1, 0)),
               scene=walk.scene)
    g = np.asarray(jax.vmap(only.sample_goal)(jax.random.split(jax.random.PRNGKey(1), 200)))
    assert np.all(g - np.asarray(walk._xy0) < -40.0)
    with pytest.raises(ValueError, match="cg_iters"):  # a scene of another physics config
        cls(dataclasses.replace(walk.config, cg_iters=walk.config.cg_iters + 1),
            scene=walk.scene)
    for bad in ((1, 1, 1), (1, 1, -1, 1), (0, 0, 0, 0), (1, 1, True, 1)):
        with pytest.raises(ValueError, match="goal_quadrant_weights"):
            envs.make_config("TripodWalk", {"goal_quadrant_weights": bad})


@pytest.mark.compile_bound
def test_goals_follow_the_study_distribution_and_are_redrawn_on_reset(walk):
    g = np.asarray(jax.vmap(walk.sample_goal)(jax.random.split(jax.random.PRNGKey(0), 2000)))
    rel = np.abs(g - np.asarray(walk._xy0))
    assert rel.min() > 40.0 and rel.max() < 100.0
    assert (g[:, 0] > walk._xy0[0]).mean() == pytest.approx(0.5, abs=0.05)
    assert (g[:, 1] > walk._xy0[1]).mean() == pytest.approx(0.5, abs=0.05)
    # through the training wrappers: an episode of 3 steps ends (truncation) and the reset
    # draws new goals (Brax's own AutoResetWrapper would replay the first ones)
    w = wrap_for_training(walk, episode_length=3)
    s = jax.jit(w.reset)(jax.random.split(jax.random.PRNGKey(5), 4))
    first = np.asarray(s.info["goal"])
    step = jax.jit(w.step)
    a = jnp.zeros((4, 9), jnp.float32)
    for _ in range(3):
        s = step(s, a)
    assert np.all(np.asarray(s.done) == 1.0) and np.all(np.asarray(s.info["truncation"]) == 1)
    second = np.asarray(s.info["goal"])
    assert np.all(np.abs(second - first) > 1e-3)
    np.testing.assert_allclose(s.obs[:, 6:8], second)
    # and the physics restarted from the settled state
    np.testing.assert_allclose(np.asarray(s.pipeline_state.x[0]),
                               np.asarray(walk._s0.x), atol=1e-5)
    s = step(s, a)
    assert np.all(np.asarray(s.info["steps"]) == 1)


@pytest.mark.compile_bound
def test_track_env_advances_waypoints(walk):
    xy0 = tuple(float(v) for v in walk._xy0)
    track = envs.make("TripodTrack", waypoints=((0.0, 0.0), (60.0, 0.0)))
    s = track.reset(jax.random.PRNGKey(0))
    assert int(s.info["waypoint"]) == 0
    np.testing.assert_allclose(s.obs[6:8], xy0, atol=1e-4)
    s = jax.jit(track.step)(s, jnp.zeros(9, jnp.float32))
    assert int(s.info["waypoint"]) == 1  # the first waypoint is where the robot stands
    np.testing.assert_allclose(s.obs[6:8], np.add(xy0, (60.0, 0.0)), atol=1e-4)
    assert float(s.done) == 0.0


@pytest.mark.compile_bound
def test_held_actions_and_the_progress_term(walk):
    """An action held for k physics steps is k steps of the same command; the progress term is
    the approach speed over them; the study's protocol counts physics steps."""
    cfg = envs.make_config("TripodWalk", dict(control_steps=3, w_progress=2.0, obs_velocity=True,
                                              obs_goal_relative=True, obs_prev_action=True))
    held = type(walk)(cfg, scene=walk.scene)
    assert held.observation_size == 8 + 6 + 2 + 9
    s0 = held.reset(jax.random.PRNGKey(3))
    a = jnp.linspace(-0.8, 0.8, 9).astype(jnp.float32)
    s1 = jax.jit(held.step)(s0, a)
    # three steps of the same env holding nothing (absolute commands: the same shortenings
    # each step), by the compiled step the default-reward check below uses too
    walk_step = jax.jit(walk.step)
    w = walk.reset(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(w.pipeline_state.x, s0.pipeline_state.x)
    steps = []
    for _ in range(3):
        w = walk_step(w, a)
        steps.append(w)
    np.testing.assert_allclose(s1.pipeline_state.x, w.pipeline_state.x, rtol=1e-5, atol=1e-4)
    d0, d1 = float(s0.metrics["distance"]), float(s1.metrics["distance"])
    assert abs(d0 - d1) > 1e-3  # it moved
    assert float(s1.metrics["reward_progress"]) == pytest.approx(2.0 * (d0 - d1) / 0.03,
                                                                 rel=2e-3)
    terms = [k for k in s1.metrics if k.startswith("reward_")]
    assert float(s1.reward) == pytest.approx(sum(float(s1.metrics[k]) for k in terms),
                                             rel=1e-5)
    np.testing.assert_allclose(s1.obs[-9:], a, atol=1e-6)  # the last command, observed
    # the default (study) reward has no progress term (its first step from the same reset)
    assert float(steps[0].metrics["reward_progress"]) == 0.0
    # 7 physics steps of the protocol = 3 held actions, reported as 9 physics steps
    res = evaluate_goals(held, lambda obs, key: (jnp.zeros(obs.shape[:-1] + (9,)), None),
                         n_goals=2, max_steps=7, progress=False)
    assert res["control_steps"] == 3
    assert [e["steps"] for e in res["episodes"]] == [9, 9]


def test_registry_and_bad_config():
    assert set(envs.ENVS) == {"TripodWalk", "TripodTrack", "TripodLeg"}
    with pytest.raises(ValueError, match="unknown env"):
        envs.make("TripodRun")
    with pytest.raises(ValueError, match="unknown WalkConfig keys"):
        envs.make_config("TripodWalk", {"goal_radius": 3})
    with pytest.raises(ValueError, match="cannot parse"):
        envs.make_config("TripodWalk", {"d_max": "abc"})
    with pytest.raises(ValueError, match="must be a number"):
        envs.make_config("TripodWalk", {"d_max": [1, 2]})
    with pytest.raises(ValueError, match="goal_min < goal_max"):
        envs.make_config("TripodWalk", {"goal_min": 120.0})
    with pytest.raises(ValueError, match="friction_model must be one of"):
        envs.make_config("TripodWalk", {"friction_model": "sticky"})
    assert envs.make_config("TripodWalk", {"friction_model": "smooth"}).friction_model == "smooth"
    with pytest.raises(ValueError, match="tangent must be one of"):
        envs.make_config("TripodWalk", {"tangent": "secant"})
    assert envs.make_config("TripodWalk", {"tangent": "warped"}).tangent == "warped"
    cfg = envs.make_config("TripodWalk", {"success_bonus": "1000", "obs_velocity": "true"})
    assert cfg.success_bonus == 1000.0 and cfg.obs_velocity is True


def test_compat_device_put_replicated_matches_the_removed_jax_function():
    patch_jax()
    assert jax.device_put_replicated is not None
    devs = jax.local_devices()
    tree = {"a": jnp.arange(3.0), "b": jnp.float32(2.0)}
    rep = device_put_replicated(tree, devs)
    assert rep["a"].shape == (len(devs), 3) and rep["b"].shape == (len(devs),)
    out = jax.pmap(lambda t: t["a"] * t["b"], axis_name="i")(rep)
    np.testing.assert_allclose(np.asarray(out)[0], [0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="at least one device"):
        device_put_replicated(tree, [])


@pytest.mark.compile_bound
def test_domain_randomisation_and_traced_hyperparameters(leg):
    """Per-copy physical parameters are pytree leaves drawn at reset; reward scales and
    spreads can be traced values (what batched sweeps vary); bad values raise."""
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    E0, nu0 = float(leg.params.E), float(leg.params.nu)
    s = jax.vmap(lambda k: leg.reset(k))(keys)
    assert np.all(np.asarray(s.info["params"].E) == np.float32(E0))  # spread 0: exact
    hyper = {"randomize_E": jnp.float32(0.2), "randomize_nu": 0.1, "w_distance": 2.0}
    s = jax.jit(jax.vmap(lambda k, h: leg.reset(k, h), in_axes=(0, None)))(keys, hyper)
    E = np.asarray(s.info["params"].E)
    assert np.all((E >= 0.8 * E0 - 1e-3) & (E <= 1.2 * E0 + 1e-3))
    assert E.std() > 0.05 * E0 and len(np.unique(E)) == len(E)  # about U(±20 %): std 11.5 %
    nu = np.asarray(s.info["params"].nu)
    assert np.all(np.abs(nu / nu0 - 1) <= 0.1 + 1e-5) and nu.std() > 0.02 * nu0
    # the step uses each copy's parameters: the same command bends soft and stiff legs alike
    # under displacement cables, but their tensions scale with E
    a = jnp.full((64, 3), 0.5, jnp.float32)
    s1 = jax.jit(jax.vmap(leg.step))(s, a)
    ten = np.asarray(s1.pipeline_state.tension).max(axis=1)
    assert np.corrcoef(ten, E)[0, 1] > 0.9
    # traced reward scale: w_distance = 2 doubles the distance term
    np.testing.assert_allclose(np.asarray(s1.metrics["reward_distance"]),
                               -2.0 * np.asarray(s1.metrics["distance"]) / 10.0, rtol=1e-5)
    with pytest.raises(ValueError, match="cannot be set per reset"):
        leg.reset(keys[0], {"mesh": 1.0})
    with pytest.raises(ValueError, match="randomize_E must lie in"):
        envs.make_config("TripodWalk", {"randomize_E": 1.0})


@pytest.mark.compile_bound
def test_nested_vmap_of_the_physics_step_merges_the_copy_axes(leg):
    """vmap over configurations of vmap over env copies runs the batched kernel on all K·B
    copies at once, with per-configuration parameters, and equals K separate batches."""
    from tripod.fem import pipeline

    body, s0 = leg.scene.body, leg.scene.settled
    K, B = 3, 4
    st = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (K, B) + a.shape), s0)
    u = jax.random.uniform(jax.random.PRNGKey(0), (K, B, 3), jnp.float32, 0.0, 10.0)
    Es = leg.params.E * jnp.asarray([0.8, 1.0, 1.2], jnp.float32)
    one = pipeline.batching_step(body)
    axes = jax.tree_util.tree_map(lambda _: None, leg.params).replace(E=0)
    f = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(axes, 0, 0)))
    out = f(leg.params.replace(E=Es), st, u)
    for k in range(K):
        ref = pipeline.step_batch(body, leg.params.replace(E=Es[k]),
                                  jax.tree_util.tree_map(lambda a, k=k: a[k], st), u[k])
        np.testing.assert_allclose(out.x[k], ref.x, atol=1e-3)
        np.testing.assert_allclose(out.tension[k], ref.tension, rtol=1e-3, atol=1e-2)
    assert float(jnp.max(jnp.abs(out.x - st.x))) > 1.0  # it moved


@pytest.mark.compile_bound
def test_residual_mode_plays_the_gait_controller_plus_the_correction(walk, smooth_robot):
    """action_mode='residual': zero action = the scripted GaitController's commands, step by
    step (same gait choice, same phase); an action adds ±residual_mm, clipped to 0..25 mm."""
    from tripod.envs.walk import TripodWalk, WalkConfig
    from tripod.robot.gait import GaitController, model_gait_dir

    env = TripodWalk(WalkConfig(action_mode="residual"), scene=walk.scene)
    assert env.observation_size == 12
    ctl = GaitController(env.scene.body.cable_names)
    s = env.reset(jax.random.PRNGKey(3))
    _check_state(env, s)
    step = jax.jit(env.step)
    cs = ctl.init(1)
    zero = jnp.zeros(9, jnp.float32)
    for _ in range(3):
        a_ctl, cs = ctl.apply(cs, s.obs[None])
        s = step(s, zero)
        np.testing.assert_allclose(s.info["command"], (np.asarray(a_ctl[0]) + 1) * 12.5,
                                   atol=1e-5)
        assert int(s.info["gait_index"]) == int(cs["gait"][0])
        assert int(s.info["gait_phase"]) == int(cs["phase"][0])
    _check_state(env, s)
    ph = 2 * np.pi * int(cs["phase"][0]) / ctl.lengths[int(cs["gait"][0])]
    np.testing.assert_allclose(s.obs[8:10], [np.cos(ph), np.sin(ph)], atol=1e-5)
    base = (np.asarray(ctl.apply(cs, s.obs[None])[0][0]) + 1) * 12.5
    r = step(s, jnp.full(9, 1.0, jnp.float32))
    np.testing.assert_allclose(r.info["command"], np.minimum(base + 3.0, 25.0), atol=1e-5)
    with pytest.raises(ValueError, match="control_steps"):
        WalkConfig(action_mode="residual", control_steps=2)
    # the gaits are those searched on the config's friction model
    env_s = TripodWalk(WalkConfig(action_mode="residual", friction_model="smooth"),
                       scene=smooth_robot)
    smooth = GaitController(env.scene.body.cable_names, gait_dir=model_gait_dir("smooth"))
    np.testing.assert_array_equal(env_s._gait.table, smooth.table)
    assert not np.array_equal(env._gait.table, smooth.table)
