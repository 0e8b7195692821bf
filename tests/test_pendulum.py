"""HeteroPendulum-v0: Pendulum-v1 at the defaults, its parameters, its vector twin, and the
pipeline on it (the generic environment, dataset and decision tests cover it through
``persim_gym.families()``)."""

import gymnasium as gym
import numpy as np
import pytest

import persim_gym
from persim_agent import api
from persim_agent.cli import main
from persim_gym import datasets


@pytest.mark.parametrize("seed", range(3))
def test_default_pendulum_equals_gymnasium_pendulum_v1(seed):
    ours, theirs = gym.make("HeteroPendulum-v0"), gym.make("Pendulum-v1")
    o1, _ = ours.reset(seed=seed)
    o2, _ = theirs.reset(seed=seed)
    assert o1.dtype == o2.dtype and np.array_equal(o1, o2)
    rng = np.random.default_rng(seed)
    for t in range(200):
        a = rng.uniform(-2.5, 2.5, 1).astype(np.float32)      # outside the bounds too: clipped
        (o1, r1, te1, tr1, _), (o2, r2, te2, tr2, _) = ours.step(a), theirs.step(a)
        assert np.array_equal(o1, o2), t                     # bit for bit
        assert r1 == pytest.approx(r2, abs=1e-6) and (te1, tr1) == (te2, tr2)
    assert tr1                                               # both truncate at 200 steps


def test_parameters_change_the_physics_as_stated():
    env = gym.make("HeteroPendulum-v0", mass=0.5, length=1.5, gravity=12.0).unwrapped
    env.reset(seed=0)
    env.set_state(np.array([np.cos(0.3), np.sin(0.3), 0.0]))
    env.step(np.array([1.0], dtype=np.float32))
    # thetadot' = (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt
    want = (3 * 12.0 / (2 * 1.5) * np.sin(0.3) + 3.0 / (0.5 * 1.5 ** 2) * 1.0) * 0.05
    assert env.get_state()[2] == pytest.approx(want, rel=1e-6)   # float32 torque, as Pendulum-v1
    with pytest.raises(ValueError, match="'mass'"):
        gym.make("HeteroPendulum-v0", mass=0.0)


def test_set_state_keeps_the_state_as_given_and_refuses_one_off_the_circle():
    env = gym.make("HeteroPendulum-v0").unwrapped
    env.reset(seed=0)
    for _ in range(3):
        obs = env.step(np.array([1.0], dtype=np.float32))[0]
    for given in (np.array([np.cos(2.5), np.sin(2.5), -3.0]), obs):   # float64, and a float32 observation
        env.set_state(given)
        np.testing.assert_allclose(env.get_state(), given, rtol=0, atol=1e-7)
        assert env.get_state().dtype == np.float64 and env._get_obs().dtype == np.float32
    before = env.get_state()
    with pytest.raises(ValueError, match=r"state\[0:2\] \(cos angle, sin angle\) = \(0.6, 0.6\) is "
                                         r"impossible: cos\^2 \+ sin\^2 must be 1 \(to 1e-06\), got 0.72"):
        env.set_state([0.6, 0.6, 0.0])       # no angle has it: refused, not rescaled to 45 degrees
    assert np.array_equal(env.get_state(), before)
    vec = gym.make_vec("HeteroPendulum-v0", num_envs=2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"state\[1, 0:2\]"):
        vec.unwrapped.set_state([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    env.show_observation([0.6, 0.6, 0.0])    # a learned model's prediction is drawn at its angle
    np.testing.assert_allclose(env.get_state(), [np.sqrt(0.5), np.sqrt(0.5), 0.0])


def test_pipeline_runs_on_the_pendulum(tmp_path, monkeypatch, capsys):
    """Build a pure dataset with the shipped policies, train, and evaluate prediction and reward
    (no paper column: the paper never ran a pendulum)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroPendulum-v0", "pure", 30, seed=0, progress=False)
    data = datasets.load_transitions("persim/pendulum/pure-v0")
    assert data.obs.shape[1] == 3 and len(np.unique(data.unit)) == 30
    sim = api.fit(data, progress=False, epochs=3, ensemble=2, dataset_id="persim/pendulum/pure-v0")
    sim.save(tmp_path / "m")
    assert main(["eval", "predict", "--model", str(tmp_path / "m"), "--units", "0,1",
                 "--episodes", "5"]) == 0
    assert main(["eval", "reward", "--model", str(tmp_path / "m"), "--units", "0", "--episodes", "1",
                 "--candidates", "30", "--horizon", "10", "--iterations", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("| 0    | mass=1, length=1, gravity=10") == 2       # predict and reward rows
    assert persim_gym.family("HeteroPendulum-v0").short_name == "pendulum"


def test_the_smallest_valid_pendulum_stays_finite_and_smaller_is_refused():
    import warnings

    import gymnasium as gym
    import numpy as np
    import pytest

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # far outside the training range, on purpose
        env = gym.make("HeteroPendulum-v0", mass=1e-3, length=1e-3)
    env.reset(seed=0)
    for _ in range(50):
        obs, reward, *_ = env.step(np.array([2.0], np.float32))
    assert np.isfinite(obs).all() and np.isfinite(reward)
    with pytest.raises(ValueError, match=r"'mass' of HeteroPendulum-v0 must .* \[0.001, 100\], got 1e-300"):
        gym.make("HeteroPendulum-v0", mass=1e-300)
