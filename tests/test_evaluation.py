"""The prediction metric and protocols, the paper's tables as data, and MPC inside a trained
simulator reaching a return."""

import persim_gym
import numpy as np
import pytest

from persim_agent import api
from persim_agent.evaluation import collect_test_trajectories, protocol, rmse_and_r2
from persim_agent.planning import MPCAgent, RandomShooting
from persim_gym import datasets
from persim_core import paper
from persim_gym.policies import load_policy


def test_rmse_and_r2_match_a_hand_computed_case_with_nan_padding():
    nan = np.nan
    true = np.array([[[0, 0], [1, 2], [nan, nan]],      # terminated after two steps
                     [[1, 1], [nan, nan], [nan, nan]],  # one valid step: no R^2
                     [[nan, nan], [nan, nan], [nan, nan]]])
    pred = np.array([[[0, 1], [1, 1], [5, 5]],
                     [[2, 1], [9, 9], [9, 9]],
                     [[0, 0], [0, 0], [0, 0]]], dtype=float)
    rmse, r2 = rmse_and_r2(true, pred)
    # episode 0: squared errors 0, 1, 0, 1 over 2 steps x 2 dims -> sqrt(2 / 4);
    # R^2 = 1 - 2 / SS_tot, SS_tot = (0.25 + 0.25) + (1 + 1) = 2.5 (means 0.5 and 1)
    assert rmse[0] == pytest.approx(np.sqrt(0.5)) and r2[0] == pytest.approx(0.2)
    assert rmse[1] == pytest.approx(np.sqrt(0.5)) and np.isnan(r2[1])
    assert np.isnan(rmse[2]) and np.isnan(r2[2])


def test_the_paper_protocol_is_what_the_published_code_measured():
    cp, hc = protocol("paper", "HeteroCartPole-v0"), protocol("paper", "HeteroHalfCheetah-v0")
    assert (cp.warmup, cp.horizon, cp.test_epsilon) == (9, 51, 0.9)
    assert protocol("paper", "HeteroMountainCar-v0").test_epsilon == 0.9
    assert hc.test_epsilon == 0.0                    # its TD3 test policy was deterministic
    clean = protocol("clean", "HeteroCartPole-v0")
    assert (clean.warmup, clean.horizon, clean.test_epsilon) == (10, 50, 0.0)
    assert protocol("clean", "HeteroCartPole-v0", test_epsilon=0.5).name == "clean+custom"
    with pytest.raises(ValueError, match="protocol must be one of paper, clean, got 'x'"):
        protocol("x", "HeteroCartPole-v0")
    with pytest.raises(ValueError, match=r"test_epsilon must be in \[0, 1\], got 1.5"):
        protocol("paper", "HeteroCartPole-v0", test_epsilon=1.5)


def test_test_epsilon_replaces_that_share_of_the_policy_actions_reproducibly():
    policy = load_policy("HeteroCartPole-v0", "test")
    agent = {"force": 10.0, "length": 0.5}
    starts, clean, _ = collect_test_trajectories("HeteroCartPole-v0", agent, 60, 9, 10, 3, policy)
    assert len(starts) == 60      # the trained policy balances: no episode ends in the warm-up
    runs = [collect_test_trajectories("HeteroCartPole-v0", agent, 60, 9, 10, 3, policy, 0.9)
            for _ in range(2)]
    # the same seed, the same actions
    assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(*runs))
    s, eps_actions, true = runs[0]
    # states diverge from the clean run and episodes terminate inside the window (NaN padding)
    assert not np.array_equal(s, starts[:len(s)])
    assert np.isnan(true).any() or len(s) < 60
    # the greedy action is kept ~ (1 - 0.9) + 0.9 / 2 = 55 % of the time
    greedy = policy.predict(s, deterministic=True)[0]
    assert 0.4 < (eps_actions[:, 0] == greedy).mean() < 0.7


def test_paper_tables_match_the_appendix_text():
    t = paper.tables()
    # cells read off the appendix (Tables 6-9, 11): value (R^2) or mean ± std
    assert t["prediction"]["HeteroMountainCar-v0"]["pure"]["PerSim"][1] == {"rmse": 0.090, "r2": 0.973}
    assert t["prediction"]["HeteroCartPole-v0"]["random"]["PerSim"][4] == {"rmse": 0.152, "r2": 0.883}
    assert t["prediction"]["HeteroCartPole-v0"]["pure-eps20"]["PerSim"][2] == {"rmse": 0.008, "r2": 0.999}
    assert t["prediction"]["HeteroHalfCheetah-v0"]["pure-eps40"]["PerSim"][2] == {"rmse": 3.742, "r2": 0.853}
    assert t["prediction"]["HeteroMountainCar-v0"]["random"]["PE-TS CaDM"][4] == {"rmse": 0.075, "r2": 0.967}
    assert t["reward"]["HeteroMountainCar-v0"]["pure"]["PerSim"][2] == {"mean": -114.1, "std": 16.1}
    assert t["reward"]["HeteroMountainCar-v0"]["random"]["MOReL-P"][2] == {"mean": -68.2, "std": 5.4}
    assert t["reward"]["HeteroHalfCheetah-v0"]["random"]["Vanilla CaDM"][0] == {"mean": 288.4, "std": 32.4}
    assert t["reward"]["HeteroHalfCheetah-v0"]["pure-eps20"]["Vanilla CaDM"][0]["mean"] == 412.0
    for env_id, tables in t["prediction"].items():
        assert set(tables) == {"random", "pure", "pure-eps20", "pure-eps40"}
        assert all(len(row) == 5 for rows in tables.values() for row in rows.values())


def test_mpc_inside_a_trained_simulator_balances_cartpole(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 100, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False,
                  steps=2500, epochs=1, ensemble=3)
    import gymnasium as gym

    returns = []
    for unit in (1, 3):   # force 10 with the default and the long pole
        env = gym.make("HeteroCartPole-v0", **sim.units[unit])
        agent = MPCAgent(sim, unit, RandomShooting(candidates=200, horizon=20, seed=0))
        obs, _ = env.reset(seed=unit)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(agent.act(obs))
            total, done = total + r, term or trunc
        returns.append(total)
    assert min(returns) >= 150, returns     # a random policy averages ~22


def test_every_family_names_each_observation_dimension():
    import gymnasium as gym

    import persim_gym

    for fam in persim_gym.families():
        dims = gym.make(fam.env_id).observation_space.shape[0]
        assert len(fam.state_names) == dims == len(set(fam.state_names)), fam.env_id


def test_paper_cells_belong_to_a_published_agent_only_with_its_other_parameters_at_their_defaults():
    """The twenty-third hostile run: `--params force=2,masscart=5` got test agent 0's published
    returns (masscart 1), as the paper's agent names only force and length."""
    from persim_agent.decisions import paper_reward
    from persim_agent.evaluation import paper_prediction

    fam = persim_gym.family("HeteroCartPole-v0")
    agent = {**fam.defaults, **fam.test_agents[0]}
    assert paper_reward(fam.env_id, "random", agent)[0] is not None
    assert paper_prediction(fam.env_id, "random", agent) is not None
    for other in ({**agent, "masscart": 5.0}, {**agent, "masspole": 0.5}):
        assert paper_reward(fam.env_id, "random", other) == (None, None)
        assert paper_prediction(fam.env_id, "random", other) is None
