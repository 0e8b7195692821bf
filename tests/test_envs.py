"""persim_gym's environments: equal to Gymnasium's at default physics, physically sensible
elsewhere, with one reward/termination implementation and clear errors on bad input."""

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import persim_gym
from persim_gym import OutOfTrainingRangeWarning

ENV_IDS = [f.env_id for f in persim_gym.families()]


def _run_pair(ours, theirs, seed, steps, action_seed):
    rng = np.random.default_rng(action_seed)
    o1, _ = ours.reset(seed=seed)
    o2, _ = theirs.reset(seed=seed)
    yield o1, o2, None, None
    for _ in range(steps):
        a = theirs.action_space.sample() if rng is None else _sample(theirs.action_space, rng)
        s1, s2 = ours.step(a), theirs.step(a)
        yield s1[0], s2[0], s1[1:4], s2[1:4]
        if s2[2] or s2[3] or s1[2] or s1[3]:
            return


def _sample(space, rng):
    if isinstance(space, gym.spaces.Discrete):
        return int(rng.integers(space.n))
    return rng.uniform(space.low, space.high).astype(space.dtype)


@pytest.mark.parametrize("seed", range(5))
def test_cartpole_equals_gymnasium_cartpole_v1(seed):
    ours, theirs = gym.make("HeteroCartPole-v0"), gym.make("CartPole-v1", max_episode_steps=200)
    n = 0
    for o1, o2, rest1, rest2 in _run_pair(ours, theirs, seed, 200, seed):
        assert o1.dtype == o2.dtype and np.array_equal(o1, o2)
        if rest1 is not None:
            assert rest1 == rest2
        n += 1
    assert n > 5


@pytest.mark.parametrize("seed", range(5))
def test_mountaincar_equals_gymnasium_mountaincar_v0(seed):
    ours, theirs = gym.make("HeteroMountainCar-v0"), gym.make("MountainCar-v0")
    n = 0
    for o1, o2, rest1, rest2 in _run_pair(ours, theirs, seed, 200, seed):
        assert np.array_equal(o1, o2)
        if rest1 is not None:
            # Gymnasium truncates at 200 steps, we at 500: compare reward and termination only
            assert rest1[:2] == rest2[:2]
        n += 1
    assert n == 201


def test_mountaincar_equals_gymnasium_through_the_goal():
    # a bang-bang controller reaches the goal, so termination is compared too
    ours, theirs = gym.make("HeteroMountainCar-v0"), gym.make("MountainCar-v0")
    o1, _ = ours.reset(seed=3)
    theirs.reset(seed=3)
    for t in range(200):
        a = 2 if o1[1] >= 0 else 0
        s1, s2 = ours.step(a), theirs.step(a)
        assert np.array_equal(s1[0], s2[0]) and s1[1:3] == s2[1:3]
        o1 = s1[0]
        if s1[2]:
            break
    assert s1[2], "the controller should reach the goal within 200 steps"


def test_halfcheetah_default_equals_halfcheetah_v5():
    ours, theirs = gym.make("HeteroHalfCheetah-v0"), gym.make("HalfCheetah-v5")
    o1, _ = ours.reset(seed=1)
    o2, _ = theirs.reset(seed=1)
    assert o1.shape == (18,) and np.array_equal(o1[1:], o2)
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = rng.uniform(-1, 1, 6)
        s1, s2 = ours.step(a), theirs.step(a)
        assert np.array_equal(s1[0][1:], s2[0])
        assert s1[1] == pytest.approx(s2[1], rel=1e-12, abs=1e-12)
        assert s1[4]["x_velocity"] == s2[4]["x_velocity"] == s1[0][0]


# ---------------------------------------------------------------- physics goes the right way

@pytest.mark.filterwarnings("ignore::persim_gym.OutOfTrainingRangeWarning")
def test_cartpole_parameters_act_in_the_physical_direction():
    def first_step(**params):
        env = gym.make("HeteroCartPole-v0", **params).unwrapped
        env.reset(seed=0)
        env.set_state([0.0, 0.0, 0.05, 0.0])
        env.step(1)
        env.step(1)
        return env.get_state()

    weak, strong = first_step(force=2.0), first_step(force=18.0)
    assert strong[1] > weak[1] > 0  # a stronger push accelerates the cart more
    short, long_ = first_step(length=0.15, force=0.0), first_step(length=0.85, force=0.0)
    # a leaning short pole falls faster than a long one (angular acceleration ~ 1/length)
    assert short[3] > long_[3] > 0
    light, heavy = first_step(masscart=0.5), first_step(masscart=3.0)
    assert light[1] > heavy[1]


def test_mountaincar_gravity_acts_in_the_physical_direction():
    def coast(g):
        env = gym.make("HeteroMountainCar-v0", gravity=g).unwrapped
        env.reset(seed=0)
        env.set_state([-0.2, 0.0])  # on the slope rising to the right
        for _ in range(5):
            env.step(1)
        return env.get_state()[1]

    assert coast(0.0035) < coast(0.001) < coast(0.0001) < 0  # rolls back faster under more gravity


def test_halfcheetah_mass_and_damping_act_in_the_physical_direction():
    def run(**params):
        env = gym.make("HeteroHalfCheetah-v0", **params).unwrapped
        env.reset(seed=0)
        return env.step(np.full(6, 0.8))[0]  # one step, before joint limits are reached

    light, heavy = run(mass_scale=0.5), run(mass_scale=1.5)
    # the same torques move the joints of a lighter body faster
    assert np.abs(light[12:]).sum() > np.abs(heavy[12:]).sum()
    free, damped = run(damping_scale=0.2), run(damping_scale=1.8)
    assert np.abs(free[12:]).sum() > np.abs(damped[12:]).sum()
    env = gym.make("HeteroHalfCheetah-v0", mass_scale=1.5).unwrapped
    base = gym.make("HeteroHalfCheetah-v0").unwrapped
    assert np.allclose(env.model.body_mass, 1.5 * base.model.body_mass)
    env.reset(options={"params": {"mass_scale": 0.5}})
    env.reset(options={"params": {"mass_scale": 0.5}})
    assert np.allclose(env.model.body_mass, 0.5 * base.model.body_mass)  # never compounds


# ---------------------------------------------------------------- switching agents

def _trajectory(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        out.append(env.step(a)[0])
    return np.array(out)


@pytest.mark.parametrize("env_id,other", [
    ("HeteroMountainCar-v0", {"gravity": 0.0005}),
    ("HeteroCartPole-v0", {"force": 3.0, "length": 0.8}),
    ("HeteroHalfCheetah-v0", {"mass_scale": 0.4, "damping_scale": 1.6}),
])
def test_switching_agents_by_reset_options_and_back(env_id, other):
    env = gym.make(env_id)
    space = env.action_space
    space.seed(0)
    actions = [space.sample() for _ in range(8)]
    original = _trajectory(env, 5, actions)
    made_with = dict(env.unwrapped.params)

    env.reset(seed=5, options={"params": other})
    assert all(env.unwrapped.params[k] == v for k, v in other.items())
    switched = np.array([env.reset(seed=5)[0]] + [env.step(a)[0] for a in actions])
    assert not np.array_equal(original, switched)
    assert np.array_equal(switched, _trajectory(gym.make(env_id, **other), 5, actions))

    env.reset(options={"params": made_with})
    assert env.unwrapped.params == made_with
    assert np.array_equal(original, _trajectory(env, 5, actions))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_options_that_are_not_a_dict_are_refused(env_id):
    env = gym.make(env_id)
    with pytest.raises(ValueError, match=r"reset options must be a dict .*got 'str'"):
        env.reset(options="str")


# ---------------------------------------------------------------- one reward / termination

def _random_transitions(env_id, n, seed):
    """n transitions from random states (set via set_state) and random actions."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    fam = persim_gym.family(env_id)
    rows = []
    # where the simulator state is the observation, transitions start from random states;
    # otherwise (MuJoCo) from the env's own resets
    obs_is_state = env.get_state().shape == env.observation_space.shape
    for i in range(n):
        if not obs_is_state:
            if i % 100 == 0:
                env.reset(seed=seed + i, options={"params": fam.sample_agents(1, seed + i, False)[0]})
        else:
            if i % 10 == 0:
                env.reset(options={"params": fam.sample_agents(1, seed + i, False)[0]})
            box = env.observation_space
            low, high = np.maximum(box.low, -3), np.minimum(box.high, 3)
            state = rng.uniform(low, high)
            if env_id == "HeteroPendulum-v0":   # (cos, sin) on the unit circle, as set_state wants
                state[:2] = np.cos(np.pi * state[0]), np.sin(np.pi * state[0])
            env.set_state(state)
        obs = env.get_state() if obs_is_state else env._get_obs()
        a = _sample(env.action_space, rng)
        next_obs, r, term, _, _ = env.step(a)
        rows.append((obs, a, env.get_state() if obs_is_state else next_obs, r, term))
    obs, act, nxt, rew, term = map(np.array, zip(*rows))
    if act.dtype.kind == "f":
        act = act.astype(np.float64)  # the env computes in float64 on the float32 sample
    return obs, act, nxt, rew, term


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reward_and_termination_functions_agree_with_env(env_id):
    fam = persim_gym.family(env_id)
    obs, act, nxt, rew, term = _random_transitions(env_id, 10_000, 0)
    if term.any():  # a family that terminates at all: both outcomes are exercised
        assert 0.01 < term.mean() < 0.99
    r_np, t_np = fam.reward(obs, act, nxt), fam.terminated(obs, act, nxt)
    assert r_np.shape == t_np.shape == (10_000,)
    np.testing.assert_allclose(r_np, rew, rtol=1e-12, atol=1e-12)
    assert np.array_equal(t_np, term)
    to = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    r_t, t_t = fam.reward(to(obs), to(act), to(nxt)), fam.terminated(to(obs), to(act), to(nxt))
    assert isinstance(r_t, torch.Tensor) and isinstance(t_t, torch.Tensor)
    np.testing.assert_allclose(r_t.numpy(), rew, rtol=1e-12, atol=1e-12)
    assert np.array_equal(t_t.numpy(), term)
    # batched over extra leading dimensions (as the planners call them)
    r2 = fam.reward(obs.reshape(100, 100, -1), act.reshape(100, 100, *act.shape[1:]),
                    nxt.reshape(100, 100, -1))
    assert r2.shape == (100, 100)


# ---------------------------------------------------------------- simulator state

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_get_state_set_state_restores_the_simulation_exactly(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(20):
        env.step(env.action_space.sample())
    snap = env.get_state()
    obs_at_snap = env._get_obs() if hasattr(env, "_get_obs") else None
    actions = [env.action_space.sample() for _ in range(15)]
    first = [env.step(a)[:3] for a in actions]
    env.set_state(snap)
    if obs_at_snap is not None:
        assert np.array_equal(env._get_obs(), obs_at_snap)
    second = [env.step(a)[:3] for a in actions]
    for (o1, r1, t1), (o2, r2, t2) in zip(first, second):
        # rewards to 1e-12: a state that is its observation may not keep an angle's turn count
        assert np.array_equal(o1, o2) and r1 == pytest.approx(r2, abs=1e-12) and t1 == t2
    with pytest.raises(ValueError, match="state must have shape"):
        env.set_state(np.zeros(7))


# ---------------------------------------------------------------- vectorised twins

@pytest.mark.parametrize("env_id,params", [
    ("HeteroCartPole-v0", {"force": [2.0, 7.0, 12.0, 18.0], "length": [0.15, 0.5, 0.6, 0.85]}),
    ("HeteroMountainCar-v0", {"gravity": [0.0001, 0.001, 0.0025, 0.0035]}),
])
def test_vector_env_steps_each_agent_like_its_single_env(env_id, params):
    n = 4
    vec = gym.make_vec(env_id, num_envs=n, **params)
    assert isinstance(vec, gym.vector.VectorEnv) and vec.num_envs == n
    singles = [gym.make(env_id, **{k: v[i] for k, v in params.items()}).unwrapped for i in range(n)]
    vec.reset(seed=0)
    for i, env in enumerate(singles):
        env.reset(seed=i)
        vec.unwrapped.state[:, i] = env.get_state()
    rng = np.random.default_rng(1)
    for _ in range(30):
        acts = rng.integers(vec.single_action_space.n, size=n)
        vobs, vrew, vterm, _, _ = vec.step(acts)
        for i, env in enumerate(singles):
            if vterm[i]:
                continue
            obs, r, term, _, _ = env.step(int(acts[i]))
            assert np.array_equal(vobs[i], obs) and vrew[i] == r and vterm[i] == term
        if vterm.any():
            break


def test_vector_env_autoresets_and_truncates_at_the_time_limit():
    vec = gym.make_vec("HeteroMountainCar-v0", num_envs=3, gravity=0.0035)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    vec.reset(seed=0)
    for t in range(500):
        obs, rew, term, trunc, _ = vec.step(np.ones(3, dtype=np.int64))
        assert obs.shape == (3, 2) and obs.dtype == np.float32
    assert trunc.all() and not term.any() and (rew == -1).all()
    obs, rew, term, trunc, _ = vec.step(np.ones(3, dtype=np.int64))
    assert (rew == 0).all() and not trunc.any() and (obs[:, 1] == 0).all()  # fresh episodes


def test_vector_env_accepts_scalars_and_rejects_wrong_lengths():
    vec = gym.make_vec("HeteroCartPole-v0", num_envs=3, force=4.0, length=[0.2, 0.4, 0.6])
    assert np.array_equal(vec.unwrapped.params["force"], [4.0, 4.0, 4.0])
    assert np.array_equal(vec.unwrapped.params["masspole"], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"'force'.*num_envs=3.*shape \(2,\)"):
        gym.make_vec("HeteroCartPole-v0", num_envs=3, force=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"'gravity'.*num_envs=2"):
        gym.make_vec("HeteroMountainCar-v0", num_envs=2, gravity=np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"'length'.*-1"):
        gym.make_vec("HeteroCartPole-v0", num_envs=2, length=[0.5, -1.0])
    with pytest.raises(ValueError, match="action"):
        vec.reset(seed=0)
        vec.step(np.array([0, 1, 2]))
    with pytest.raises(ValueError, match=r"'mass_scale'.*num_envs=2"):
        gym.make_vec("HeteroHalfCheetah-v0", num_envs=2, mass_scale=[1.0, 1.0, 1.0])


@pytest.mark.parametrize("asynchronous", [False, True])
def test_halfcheetah_vector_env_has_per_env_agents(asynchronous):
    masses = [0.5, 1.0, 1.5]
    vec = gym.make_vec("HeteroHalfCheetah-v0", num_envs=3, mass_scale=masses,
                       damping_scale=[1.0, 1.0, 1.0], asynchronous=asynchronous)
    try:
        obs, _ = vec.reset(seed=0)
        assert obs.shape == (3, 18)
        params = vec.get_attr("params")
        assert [p["mass_scale"] for p in params] == masses
        obs, rew, term, trunc, _ = vec.step(np.full((3, 6), 0.5))
        assert obs.shape == (3, 18) and rew.shape == (3,)
        single = gym.make("HeteroHalfCheetah-v0", mass_scale=1.5)
        single.reset(seed=2)  # SyncVectorEnv seeds sub-env i with seed + i
        assert np.array_equal(single.step(np.full(6, 0.5))[0], obs[2])
    finally:
        vec.close()


# ---------------------------------------------------------------- checkers

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_and_sb3_env_checkers_pass(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        warnings.filterwarnings("ignore", message=".*settotalmass.*")
        # Gymnasium's own CartPole and HalfCheetah spaces have infinite bounds, as ours do
        warnings.filterwarnings("ignore", message=".*infinity.*")
        # ... and Gymnasium's Pendulum its torque range [-2, 2]
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id), warn=True)


def test_string_entry_points_and_json_kwargs():
    for env_id in ENV_IDS:
        spec = gym.spec(env_id)
        assert isinstance(spec.entry_point, str) and isinstance(spec.vector_entry_point, str)
    env = gym.make("persim_gym:HeteroCartPole-v0", force=np.float64(3.0))
    assert type(env.unwrapped.params["force"]) is float
    assert json.loads(json.dumps(env.spec.kwargs)) == {"force": 3.0}  # Minari stores the spec as JSON
    assert env.spec.max_episode_steps == 200
    assert gym.spec("HeteroMountainCar-v0").max_episode_steps == 500
    assert gym.spec("HeteroHalfCheetah-v0").max_episode_steps == 1000


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("env_id,kwargs,exc,pattern", [
    ("HeteroCartPole-v0", {"forc": 10.0}, ValueError,
     r"unknown parameter 'forc'.*known parameters: force, length"),
    ("HeteroCartPole-v0", {"force": "strong"}, TypeError, r"'force'.*real number.*\[0, 1000\].*'strong'"),
    ("HeteroCartPole-v0", {"force": True}, TypeError, r"'force'.*True"),
    ("HeteroCartPole-v0", {"length": 0.0}, ValueError, r"'length'.*\[0.001, 100\].*0\.0"),
    ("HeteroCartPole-v0", {"length": float("nan")}, ValueError, r"'length'.*finite.*nan"),
    ("HeteroMountainCar-v0", {"gravity": float("inf")}, ValueError, r"'gravity'.*inf"),
    ("HeteroMountainCar-v0", {"gravity": -0.001}, ValueError, r"'gravity'.*\[0, 0\.1\].*-0\.001"),
    ("HeteroHalfCheetah-v0", {"mass_scale": 0.0}, ValueError, r"'mass_scale'.*\[0.001, 10\]"),
    ("HeteroHalfCheetah-v0", {"damping_scale": [1.0]}, TypeError, r"'damping_scale'"),
])
def test_bad_parameters_are_refused_with_their_name_value_and_range(env_id, kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        gym.make(env_id, **kwargs)
    env = gym.make(env_id)
    with pytest.raises(exc, match=pattern):
        env.reset(options={"params": kwargs})


def test_out_of_training_range_is_accepted_with_a_warning():
    with pytest.warns(OutOfTrainingRangeWarning, match=r"'force'.*25.*\[2, 18\]"):
        env = gym.make("HeteroCartPole-v0", force=25.0)
    assert env.unwrapped.params["force"] == 25.0


@pytest.mark.parametrize("env_id,action", [
    ("HeteroCartPole-v0", 2), ("HeteroCartPole-v0", -1), ("HeteroMountainCar-v0", 3),
    ("HeteroMountainCar-v0", 0.5), ("HeteroHalfCheetah-v0", np.zeros(5)),
    ("HeteroHalfCheetah-v0", np.full(6, np.nan)),
])
def test_actions_outside_the_space_are_refused(env_id, action):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


# ---------------------------------------------------------------- the family record

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_family_record(env_id):
    fam = persim_gym.family(env_id)
    assert fam is persim_gym.family("persim_gym:" + env_id)
    assert len(fam.test_agents) == 5 and len(fam.policy_training_agents) in (4, 5)
    agents = fam.sample_agents(500, seed=0)
    assert agents[:5] == [dict(a) for a in fam.test_agents]
    for p in fam.params:
        if p.varied:
            xs = np.array([a[p.name] for a in agents[5:]])
            assert p.train_low <= xs.min() and xs.max() <= p.train_high
            assert xs.std() > 0.2 * (p.train_high - p.train_low)  # spread over the range
    assert agents == fam.sample_agents(500, seed=0)
    assert agents != fam.sample_agents(500, seed=1)
    assert fam.sample_agents(3, seed=0, include_test_agents=False)[0] != agents[0]
    with pytest.raises(ValueError, match="n=3.*5 test agents"):
        fam.sample_agents(3, seed=0)
    for agent in agents[:20]:
        gym.make(env_id, **agent)  # every sampled agent is a valid env


def test_unknown_family():
    with pytest.raises(ValueError, match="unknown environment 'Pendulum-v1'.*HeteroCartPole-v0"):
        persim_gym.family("Pendulum-v1")


def test_nearest_policy_training_agent():
    fam = persim_gym.family("HeteroCartPole-v0")
    assert fam.nearest({"force": 2.0, "length": 0.5}, fam.policy_training_agents) == 0
    assert fam.nearest({"force": 10.0, "length": 0.8}, fam.policy_training_agents) == 3


def test_import_persim_does_not_load_mujoco():
    """MuJoCo is imported when a MuJoCo env is made, not by ``import persim_gym`` / ``persim_agent``."""
    import subprocess
    import sys

    code = ("import sys, persim_gym, persim_agent; assert 'mujoco' not in sys.modules; "
            "import gymnasium as gym; gym.make('HeteroHalfCheetah-v0'); assert 'mujoco' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_halfcheetah_compiles_without_mujocos_settotalmass_notice(tmp_path, monkeypatch, capfd):
    import threading

    import mujoco
    from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

    seen = []

    def mine(message):
        seen.append(message)

    mujoco.set_mju_user_warning(mine)
    try:
        HalfCheetahEnv()                # Gymnasium's own env: does this MuJoCo send the notice?
        if not any("settotalmass" in m for m in seen):
            pytest.skip(f"MuJoCo {mujoco.__version__} does not report settotalmass")
        seen.clear()
        gym.make("HeteroHalfCheetah-v0", mass_scale=1.5).reset(seed=0)
        assert mujoco.get_mju_user_warning() is mine and seen == []   # restored, not sent it
    finally:
        mujoco.set_mju_user_warning(None)
    monkeypatch.chdir(tmp_path)
    capfd.readouterr()
    env = gym.make_vec("HeteroHalfCheetah-v0", num_envs=3)
    env.reset(seed=0)
    # compiles in several threads take turns with the process-wide callback
    threads = [threading.Thread(target=lambda: [gym.make("HeteroHalfCheetah-v0") for _ in range(4)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert "settotalmass" not in capfd.readouterr().err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and mujoco.get_mju_user_warning() is None


@pytest.mark.parametrize("env_id, options, message", [
    ("HeteroCartPole-v0", {"low": -1e39, "high": 1e39}, "low/high give an impossible initial state"),
    ("HeteroMountainCar-v0", {"low": 5, "high": 6}, r"state\[0\] \(position\) = 5\.6.* in \[-1\.2, 0\.6\]"),
    ("HeteroPendulum-v0", {"y_init": 100}, r"x_init/y_init give an impossible initial state"),
    ("HeteroCartPole-v0", {"parms": {"force": 2.0}},
     r"unknown reset option\(s\) \['parms'\].*params, low, high"),
    ("HeteroHalfCheetah-v0", {"low": 1}, r"unknown reset option\(s\) \['low'\] for HeteroHalfCheetah-v0"),
    # the fifteenth run: numpy's OverflowError, naming no option
    ("HeteroCartPole-v0", {"low": float("nan"), "high": 0.1},
     "reset option low must be a finite number bounding the initial state, got nan"),
    ("HeteroPendulum-v0", {"x_init": float("inf"), "y_init": 1.0}, "reset option x_init must be a finite"),
    ("HeteroMountainCar-v0", {"high": "0.1"}, "reset option high must be a finite number"),
])
def test_reset_options_that_give_an_impossible_state_or_are_unknown_are_refused(env_id, options, message):
    """The tenth hostile run: Gymnasium's low/high gave -inf or out-of-space states, and a
    mistyped key was ignored (the learned env refused both)."""
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # Gymnasium's own cast of 1e39 to float32
        with pytest.raises(ValueError, match=message):
            env.reset(seed=0, options=options)
    obs, _ = env.reset(seed=0, options={"low": -0.1, "high": 0.1} if "Pole" in env_id else None)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("env_id", ["HeteroCartPole-v0", "HeteroMountainCar-v0", "HeteroPendulum-v0"])
def test_state_before_reset_is_refused_in_one_sentence(env_id):
    """The eleventh hostile run: a NaN state, or an AttributeError from inside the env."""
    single, vector = gym.make(env_id).unwrapped, gym.make_vec(env_id, num_envs=2)
    step = lambda: single.step(single.action_space.sample())   # noqa: E731
    for call, name in ((single.get_state, "get_state"), (step, "step"), (vector.get_state, "get_state")):
        with pytest.raises(RuntimeError, match=rf"call reset\(\) before {name}\(\)"):
            call()


@pytest.mark.parametrize("env_id", ["HeteroCartPole-v0", "HeteroMountainCar-v0", "HeteroPendulum-v0"])
def test_a_vector_env_too_large_for_memory_is_refused_before_it_allocates(env_id):
    """The twentieth hostile run: `make_vec(..., num_envs=10**9)` asked numpy for 15 GiB and ended
    in a MemoryError traceback (PersonalizedSim-v0 refused it up front)."""
    with pytest.raises(ValueError, match=r"num_envs=1000000000 would need about [0-9.]+ GiB"):
        gym.make_vec(env_id, num_envs=10**9, vectorization_mode="vector_entry_point")


def test_an_int_beyond_floats_range_and_params_that_are_no_dict_are_one_line_errors():
    """The twentieth hostile run: `force=10**400` was an OverflowError, `reset(options={"params":
    [1]})` a TypeError ('list' object is not a mapping)."""
    with pytest.raises(ValueError, match=r"parameter 'force' of HeteroCartPole-v0 must be finite .* "
                                         r"got 1000+\.\.\.$"):
        gym.make("HeteroCartPole-v0", force=10**400)
    env = gym.make("HeteroCartPole-v0")
    with pytest.raises(ValueError, match=r"reset option params must be a dict of parameter values"):
        env.reset(options={"params": [1]})
