"""Planners, MPC with the true env, PersonalizedSim-v0 and SB3 inside it."""

import dataclasses
import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import persim_agent  # noqa: F401  (registers PersonalizedSim-v0)
import persim_gym
from persim_gym.policies import quiet_logger
from persim_agent import api
from persim_agent.cli import main
from persim_agent.decisions import RewardSettings
from persim_agent.planning import (CEM, ICEM, CEMSettings, MPCAgent, RandomShooting,
                                   RandomShootingSettings, TrueEnvEvaluator)
from persim_gym import datasets


class ToyDiscrete:
    """Return = number of 1s among the first three actions: the optimum starts with 1."""

    action_space = gym.spaces.Discrete(3)

    def set_start(self, obs, state=None):
        pass

    def returns(self, actions):
        return (actions[:, :3] == 1).sum(1) - 0.01 * (actions[:, 3:] == 2).sum(1)


class ToyContinuous:
    """Return = -||a - target||^2 summed over the horizon: the optimum is a = target."""

    action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
    target = np.array([0.3, -0.6])

    def set_start(self, obs, state=None):
        pass

    def returns(self, actions):
        return -((actions - self.target) ** 2).sum((1, 2))


def test_planners_find_the_optimum_of_a_toy_problem():
    rs = RandomShooting(candidates=500, horizon=6)
    assert rs(ToyDiscrete()) == 1
    assert (rs.plan[:3] == 1).all()
    cem = CEM(candidates=200, horizon=5, elites=20, iterations=8)
    a = cem(ToyContinuous())
    assert a.shape == (2,) and np.abs(a - ToyContinuous.target).max() < 0.05
    # warm start: the next plan begins from the shifted mean
    assert np.abs(cem.mean[:-1] - ToyContinuous.target).max() < 0.1
    icem = ICEM(candidates=200, horizon=5, elites=20, iterations=6)
    a = icem(ToyContinuous())
    assert a.shape == (2,) and np.abs(a - ToyContinuous.target).max() < 0.1
    assert icem._kept.shape == (6, 5, 2)  # 30 % of the elites carried to the next step
    assert [icem.settings.population(i) for i in range(4)] == [200, 160, 128, 102]


class Counting(ToyContinuous):
    """Records the population sizes it was asked to score."""

    def __init__(self):
        self.sizes = []

    def returns(self, actions):
        self.sizes.append(len(actions))
        return super().returns(actions)


def test_icem_shrinks_its_population_and_reuses_elites():
    icem, toy = ICEM(), Counting()            # the iCEM authors' HalfCheetah settings
    icem(toy)
    assert toy.sizes == [40, 32 + 3, 25 + 3 + 1]   # decay 1.25, 3 kept elites, the mean last
    toy.sizes.clear()
    icem(toy)
    assert toy.sizes == [40 + 3, 32 + 3, 25 + 3 + 1]  # last step's elites, shifted, join round 1
    assert icem.sequences_per_step == 107 and icem.max_sequences == 44
    assert CEM().sequences_per_step == 1200 and RandomShooting().sequences_per_step == 1000
    icem.reset()
    assert icem._kept is None and icem.mean is None
    # the sixteenth hostile run: decay ** round overflowed mid-episode (decay 1000, 200 rounds)
    from persim_agent.planning import ICEMSettings

    assert ICEMSettings(decay=1000.0, iterations=200).population(199) == 20


def test_a_policy_guide_seeds_icem_with_its_sequence_once():
    target = np.broadcast_to(ToyContinuous.target, (5, 2))
    toy = Counting()
    guided = ICEM(candidates=4, elites=2, iterations=1, horizon=5)
    guided.prior = target.copy()                       # the optimum, as a perfect policy would give
    np.testing.assert_allclose(guided(toy), ToyContinuous.target)
    assert toy.sizes == [4 + 1 + 1] and guided.prior is None   # one candidate more, used once
    plain = ICEM(candidates=4, elites=2, iterations=1, horizon=5)
    assert np.abs(plain(ToyContinuous()) - ToyContinuous.target).max() > 0.01
    with pytest.raises(ValueError, match=r"prior must be an action sequence of shape \(5, 2\)"):
        guided.prior = np.zeros((4, 2))
        guided(ToyContinuous())
    calls = []
    agent = MPCAgent(ToyContinuous(), planner=ICEM(candidates=4, elites=2, iterations=1, horizon=5),
                     guide=lambda obs: calls.append(obs) or target.copy())
    np.testing.assert_allclose(agent.act(np.zeros(3)), ToyContinuous.target)
    assert len(calls) == 1
    with pytest.raises(ValueError, match="guide seeds iCEM's first mean; the planner is CEM"):
        MPCAgent(ToyContinuous(), planner=CEM(), guide=lambda obs: target)
    with pytest.raises(ValueError, match=r"\(--guide-policy-file\) seeds iCEM's search; the planner is cem"):
        RewardSettings(plan=CEMSettings(), guide_policy_file="p.zip")
    with pytest.raises(ValueError, match="guides planner mpc one episode at a time"):
        RewardSettings(lockstep=2, guide_policy_file="p.zip")


def test_colored_noise_has_unit_variance_and_the_asked_correlation():
    from persim_agent.planning import colored_noise

    rng = np.random.default_rng(0)
    for beta, lag1 in ((0.0, 0.0), (2.0, 0.88)):
        x = colored_noise(beta, (20_000, 30), rng)
        corr = (x[:, 1:] * x[:, :-1]).mean() / (x * x).mean()
        assert abs(x.std() - 1) < 0.02 and abs(corr - lag1) < 0.03


@pytest.mark.parametrize("params", [{}, {"force": 2.0}, {"length": 0.15}])
def test_mpc_with_the_true_env_balances_cartpole_for_200_steps(params):
    env = gym.make("HeteroCartPole-v0", **params)
    agent = MPCAgent(TrueEnvEvaluator("HeteroCartPole-v0", env.unwrapped.params, 1000),
                     planner=RandomShooting(candidates=1000, horizon=50))  # the paper's budget
    obs, _ = env.reset(seed=0)
    for t in range(200):
        obs, r, term, trunc, _ = env.step(agent.act(obs, env.unwrapped.get_state()))
        assert not term
    assert trunc


def test_personalized_sim_env_passes_the_checkers(cartpole_model):
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=3)
    real = gym.make("HeteroCartPole-v0")
    assert env.observation_space == real.observation_space and env.action_space == real.action_space
    assert env.unwrapped.params["length"] == 0.85
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env, warn=True)


def test_personalized_sim_env_is_seeded_bounded_and_time_limited(cartpole_model):
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, start="dataset",
                   uncertainty_penalty=0.5)
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=7)
        traj = [obs]
        for t in range(300):
            obs, r, term, trunc, info = env.step(t % 2)
            assert env.observation_space.contains(obs) and np.isfinite(r)
            assert r <= 1.0 and info["disagreement"] >= 0
            traj.append(obs)
            if term or trunc:
                break
        runs.append(np.array(traj))
    assert np.array_equal(runs[0], runs[1])
    assert t < 200  # terminated by the family's rule or cut at the real env's 200-step limit
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, max_disagreement=1e-9)
    env.reset(seed=0)
    assert env.step(1)[3]  # truncated: the members disagree more than allowed


def test_vector_personalized_sim_env_steps_a_batch(cartpole_model):
    vec = gym.make_vec("PersonalizedSim-v0", num_envs=64, model=str(cartpole_model), unit=2)
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (64, 4)
    done_seen = False
    for _ in range(100):
        obs, r, term, trunc, info = vec.step(np.ones(64, dtype=np.int64))
        assert obs.shape == (64, 4) and r.shape == (64,) and "disagreement" not in info
        done_seen |= bool((term | trunc).any())
    assert done_seen  # pushing right always ends an episode
    # stepping each env's own member alone gives what the full ensemble gives for that member
    core, rng = vec.unwrapped.core, np.random.default_rng(0)
    o = rng.uniform(-0.1, 0.1, (64, 4))
    a, members = rng.integers(2, size=64), rng.integers(core.sim.members, size=64)
    fast = core.step(o, a, members, (64,))
    full = core.sim.predict(np.full(64, 2), o, a)[members, np.arange(64)]
    assert np.allclose(fast[0], full, atol=1e-6) and fast[4] is None
    penalised = gym.make_vec("PersonalizedSim-v0", num_envs=8, model=str(cartpole_model), unit=2,
                             uncertainty_penalty=0.1)
    penalised.reset(seed=0)
    assert penalised.step(np.ones(8, dtype=np.int64))[4]["disagreement"].shape == (8,)


def test_sb3_trains_inside_the_learned_simulator(cartpole_model, tmp_path, capsys):
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=1)
    quiet_logger(PPO("MlpPolicy", env, n_steps=128, batch_size=64, seed=0, device="cpu")).learn(256)
    out = tmp_path / "ppo.zip"
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "1", "--algo", "ppo",
                 "--steps", "256", "--out", str(out), "--episodes", "2"]) == 0
    assert out.exists() and "return on the real HeteroCartPole-v0" in capsys.readouterr().out
    js = tmp_path / "r.json"
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy-file",
                 str(out), "--units", "1", "--episodes", "2", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["settings"]["planner"] == "sb3" and res["units"][0]["episodes"] == 2
    assert set(res["units"][0]) >= {"unit", "params", "mean_return", "std_return", "episodes"}
    # read from its weights only, the policy acts exactly as SB3's own loader restores it
    from persim_agent.decisions import _load_sb3

    obs = np.random.default_rng(0).uniform(-0.1, 0.1, (300, 4)).astype(np.float32)
    ours, sb3s = _load_sb3(out, "HeteroCartPole-v0"), PPO.load(out, device="cpu")
    assert np.array_equal(ours.predict(obs, deterministic=True)[0], sb3s.predict(obs, deterministic=True)[0])


def test_eval_reward_cli_with_true_env_mpc(cartpole_model, tmp_path, capsys):
    js = tmp_path / "mpc.json"
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "true-mpc",
                 "--units", "0", "--episodes", "1", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "paper true env + MPC" in out and "197.7" in out  # paper's PerSim cell, unit 0, random
    assert json.loads(js.read_text())["units"][0]["mean_return"] == 200.0
    # (MPC inside a trained simulator: tests/test_evaluation.py)


def test_bad_input_to_decisions(cartpole_model, tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown unit 40: this simulator has units 0..39"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=40)
    with pytest.raises(ValueError, match="simulator of HeteroCartPole-v0, not of HeteroMountainCar-v0"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, env_id="HeteroMountainCar-v0")
    with pytest.raises(ValueError, match="member must be 'random' or 'mean'"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, member="best")
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \{0, ..., 1\}"):
        env.step(2)
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "sac",
                 "--steps", "10", "--out", str(tmp_path / "x.zip")]) == 2
    assert "algo must be one of ppo, dqn for this action space" in capsys.readouterr().err
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3"]) == 2
    assert "planner 'sb3' needs a policy file" in capsys.readouterr().err
    (tmp_path / "stray.zip").write_bytes(b"not a policy")
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3",
                 "--policy-file", str(tmp_path / "stray.zip")]) == 2
    assert "has no card stray.json" in capsys.readouterr().err


def test_bf16_planning_ranks_like_fp32(cartpole_model):
    from persim_agent.planning import SimulatorEvaluator

    sim = persim_agent.PersonalizedSimulator.load(cartpole_model)
    seqs = np.random.default_rng(0).integers(2, size=(200, 20))
    scores = []
    for bf16 in (False, True):
        ev = SimulatorEvaluator(sim, 2, bf16=bf16)
        ev.set_start(np.array([0.0, 0.1, 0.02, -0.1], dtype=np.float32))
        scores.append(ev.returns(seqs))
    assert scores[1].dtype == np.float32 and np.corrcoef(*scores)[0, 1] > 0.95
    # the fp32 planning path (frozen weights) scores what the simulator's own rollout gives
    fam = persim_gym.family(sim.env_id)
    path = sim.rollout(np.full(200, 2), np.repeat([[0.0, 0.1, 0.02, -0.1]], 200, 0), seqs)
    s, nxt = path[:, :, :-1], path[:, :, 1:]
    r = fam.reward(s, seqs[None], nxt)
    ended = fam.terminated(s, seqs[None], nxt)[..., :-1]
    alive = np.cumprod(np.concatenate([np.ones((*r.shape[:2], 1)), ~ended], -1), -1)
    np.testing.assert_allclose(scores[0], (r * alive).sum(-1).mean(0), rtol=1e-4, atol=1e-3)


def test_uncertainty_penalty_subtracts_the_members_spread_at_every_live_step(cartpole_model, capsys):
    from persim_agent.planning import SimulatorEvaluator

    sim = persim_agent.PersonalizedSimulator.load(cartpole_model)
    start = np.array([0.0, 0.3, 0.05, -0.2], dtype=np.float32)
    seqs = np.random.default_rng(1).integers(2, size=(100, 15))
    scores = {}
    for lam in (0.0, 2.0):
        ev = SimulatorEvaluator(sim, 1, uncertainty_penalty=lam)
        ev.set_start(start)
        scores[lam] = ev.returns(seqs)
    fam = persim_gym.family(sim.env_id)
    path = sim.rollout(np.full(100, 1), np.repeat(start[None], 100, 0), seqs)   # (M, K, H + 1, D)
    s, nxt = path[:, :, :-1], path[:, :, 1:]
    spread = np.linalg.norm(nxt - nxt.mean(0), axis=-1).max(0)                    # (K, H)
    ended = fam.terminated(s, seqs[None], nxt)[..., :-1]
    alive = np.cumprod(np.concatenate([np.ones((*ended.shape[:2], 1)), ~ended], -1), -1)  # (M, K, H)
    assert spread.mean() > 0.01                      # the members do disagree
    np.testing.assert_allclose(scores[0.0] - scores[2.0], 2.0 * (alive * spread).sum(-1).mean(0),
                               rtol=1e-3, atol=1e-3)
    assert RewardSettings(uncertainty_penalty=2.0).for_model(sim).record()["uncertainty_penalty"] == 2.0
    with pytest.raises(ValueError, match="uncertainty_penalty must be a finite number >= 0, got -1"):
        SimulatorEvaluator(sim, 1, uncertainty_penalty=-1)
    with pytest.raises(ValueError, match="applies to planning in the learned simulator"):
        RewardSettings("true-mpc", uncertainty_penalty=1.0)
    assert main(["eval", "reward", "--model", str(cartpole_model), "--uncertainty-penalty", "nan",
                 "--episodes", "1", "--units", "0"]) == 2
    assert "uncertainty_penalty must be a finite number >= 0, got nan" in capsys.readouterr().err


def test_planner_settings_are_typed_checked_once_and_recorded_whole(cartpole_model, tmp_path):
    from persim_agent.planning import ICEMSettings, planner_settings

    rs = planner_settings(True, candidates=64, horizon=8)
    assert rs == RandomShootingSettings(64, 8) and isinstance(rs.build(), RandomShooting)
    cem = planner_settings(False, candidates=50, iterations=2)
    assert (cem.candidates, cem.elites, cem.iterations, cem.horizon) == (50, 12, 2, 30)
    assert CEMSettings() == CEMSettings(elites=50)          # the paper's 50 of 200
    with pytest.raises(ValueError, match=r"CEMSettings.elites must be in 1..candidates-1 \(49\)"):
        planner_settings(False, candidates=50, elites=50)
    with pytest.raises(ValueError, match="iterations: not a setting of random-shooting"):
        planner_settings(True, iterations=3)
    icem = planner_settings(False, optimizer="icem", candidates=60)
    assert (icem.candidates, icem.elites, icem.iterations, icem.beta) == (60, 15, 3, 0.25)
    assert ICEMSettings().elites == 10 and ICEMSettings().sequences_per_step == 107
    with pytest.raises(ValueError, match="optimizer must be one of random-shooting, cem, icem"):
        planner_settings(False, optimizer="mppi")
    with pytest.raises(ValueError, match="discrete actions are planned by random-shooting, not icem"):
        planner_settings(True, optimizer="icem")
    with pytest.raises(ValueError, match="RandomShootingSettings.horizon must be an integer >= 1, got 0"):
        planner_settings(True, horizon=0)
    with pytest.raises(ValueError, match="beta: not a setting of cem"):
        planner_settings(False, beta=0.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cem.horizon = 3
    sim = persim_agent.PersonalizedSimulator.load(cartpole_model)
    with pytest.raises(ValueError, match="discrete actions, planned by random-shooting, not cem"):
        RewardSettings(plan=CEMSettings()).for_model(sim)
    # one object from the flags to the result file, recorded whole
    js = tmp_path / "settings.json"
    assert main(["eval", "reward", "--model", str(cartpole_model), "--units", "2", "--episodes", "1",
                 "--candidates", "64", "--horizon", "8", "--seed", "3", "--json", str(js)]) == 0
    recorded = json.loads(js.read_text())["settings"]
    want = RewardSettings(plan=RandomShootingSettings(64, 8), episodes=1, seed=3)
    assert recorded == json.loads(json.dumps(want.record()))
    assert recorded["plan"] == {"candidates": 64, "horizon": 8} and recorded["optimizer"] == "random-shooting"
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3",
                 "--policy-file", "x.zip",
                 "--horizon", "8"]) == 2
    js = tmp_path / "small.json"
    assert main(["eval", "reward", "--model", str(cartpole_model), "--units", "2", "--episodes", "1",
                 "--candidates", "64", "--horizon", "8", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["units"][0]["episodes"] == 1


def test_true_env_mpc_drives_the_half_cheetah_forward():
    env = gym.make("HeteroHalfCheetah-v0")
    obs, _ = env.reset(seed=0)
    agent = MPCAgent(TrueEnvEvaluator("HeteroHalfCheetah-v0", env.unwrapped.params, 40),
                     planner=CEM(candidates=40, elites=10, horizon=10, iterations=2))
    total = 0.0
    for _ in range(30):
        obs, r, *_ = env.step(agent.act(obs, env.unwrapped.get_state()))
        total += r
    assert total > 10.0  # planning with the true MuJoCo model runs forward (measured: 37.3)
    icem = ICEM(candidates=30, elites=6, horizon=10, iterations=2)
    agent = MPCAgent(TrueEnvEvaluator("HeteroHalfCheetah-v0", env.unwrapped.params,
                                      icem.max_sequences), planner=icem)
    obs, _ = env.reset(seed=0)
    total = 0.0
    for _ in range(30):
        obs, r, *_ = env.step(agent.act(obs, env.unwrapped.get_state()))
        total += r
    assert total > 10.0  # iCEM's shrinking populations fit the evaluator's 33 sub-envs


def test_synthetic_episodes_are_mpc_plans_executed_in_the_simulator(cartpole_model):
    import persim_gym
    from persim_agent import PersonalizedSimulator
    from persim_agent.synthetic import synthetic_episodes

    sim = PersonalizedSimulator.load(cartpole_model)
    budget = dict(plan=RandomShootingSettings(candidates=100, horizon=10))
    tr = synthetic_episodes(sim, 2, episodes=3, seed=0, execute=5, progress=False, **budget)
    again = synthetic_episodes(sim, 2, episodes=3, seed=0, execute=5, progress=False, **budget)
    assert np.array_equal(tr.obs, again.obs) and np.array_equal(tr.action, again.action)
    ends = np.r_[tr.episode_start[1:], len(tr)] - 1
    done = tr.terminated | tr.truncated
    assert len(tr.episode_start) == 3 and done[ends].all() and done.sum() == 3
    inner = np.setdiff1d(np.arange(len(tr) - 1), ends)
    assert np.array_equal(tr.next_obs[inner], tr.obs[inner + 1])
    # every step is the ensemble-mean prediction, clipped into the observation space
    space = gym.make("HeteroCartPole-v0").observation_space
    want = np.clip(sim.predict(np.full(len(tr), 2), tr.obs, tr.action).mean(0), space.low, space.high)
    assert np.allclose(tr.next_obs, want, atol=1e-5)
    fam = persim_gym.family("HeteroCartPole-v0")
    assert np.allclose(tr.reward, fam.reward(tr.obs, tr.action, tr.next_obs))
    assert (tr.unit == 2).all() and tr.units[2] == sim.units[2]
    for bad in ({"episodes": 0}, {"execute": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            synthetic_episodes(sim, 2, progress=False, **budget, **bad)


def test_sac_trains_in_short_rollouts_branched_from_the_units_own_states(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroHalfCheetah-v0", "random", 6, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/halfcheetah/random-v0"), progress=False,
                  epochs=1, ensemble=2, dataset_id="persim/halfcheetah/random-v0")
    sim.save(tmp_path / "hc")
    env = gym.make("PersonalizedSim-v0", model=str(tmp_path / "hc"), unit=2, start="unit", horizon=10)
    own = datasets.load_transitions("persim/halfcheetah/random-v0")
    own = own.obs[own.unit == 2]
    obs, _ = env.reset(seed=0)
    assert np.isclose(own, obs, atol=1e-6).all(1).any()   # a state of unit 2's own trajectory
    for t in range(10):
        *_, trunc, _ = env.step(env.action_space.sample())
    assert trunc                                            # the rollout horizon cut it
    out = tmp_path / "sac.zip"
    assert main(["policy", "train", "--model", str(tmp_path / "hc"), "--units", "2", "--algo", "sac",
                 "--steps", "300", "--start", "unit", "--rollout-horizon", "10", "--out", str(out),
                 "--episodes", "1"]) == 0
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["simulator_options"]["start"] == "unit" and card["simulator_options"]["horizon"] == 10
    assert card["ms_per_action"] > 0 and np.isfinite(card["real_return_mean"])
    assert "ms per action" in capsys.readouterr().out


def test_planning_together_gives_each_agent_the_action_it_plans_alone(cartpole_model):
    from persim_agent.decisions import evaluate_reward
    from persim_agent.planning import SimulatorEvaluator, plan_together

    sim = persim_agent.PersonalizedSimulator.load(cartpole_model)
    units, starts = [0, 3, 7], np.random.default_rng(0).uniform(-0.05, 0.05, (3, 4))
    ev = SimulatorEvaluator(sim, 0)
    ev.set_starts(starts, units)
    seqs = np.random.default_rng(1).integers(2, size=(3, 64, 12))
    batched = ev.returns(seqs)
    assert batched.shape == (3, 64)
    for i, u in enumerate(units):                     # each row scored as its own unit would be
        alone = SimulatorEvaluator(sim, u)
        alone.set_start(starts[i])
        np.testing.assert_allclose(batched[i], alone.returns(seqs[i]), rtol=1e-5, atol=1e-5)
    together = plan_together([RandomShooting(candidates=64, horizon=12, seed=i) for i in range(3)], ev)
    for i, u in enumerate(units):
        alone = MPCAgent(sim, u, RandomShooting(candidates=64, horizon=12, seed=i))
        assert together[i] == alone.act(starts[i])
    # whole episodes side by side: the returns of one at a time (chunks of 3 and 1)
    one = RewardSettings(plan=RandomShootingSettings(candidates=32, horizon=8), episodes=2)
    three = evaluate_reward(sim, replace(one, lockstep=3), [0, 1], progress=False)
    alone = evaluate_reward(sim, one, [0, 1], progress=False)
    assert [r.returns for r in three] == [r.returns for r in alone]


def test_icem_planning_together_in_a_half_cheetah_simulator():
    from persim_agent.model import TensorDynamicsModel
    from persim_agent.planning import plan_together
    from persim_agent.presets import preset
    from persim_agent.training import Normaliser

    p, fam = preset("HeteroHalfCheetah-v0"), persim_gym.family("HeteroHalfCheetah-v0")
    model = TensorDynamicsModel(10, 18, p.rank, p.state_hidden, action_dim=6,   # untrained weights
                                action_hidden=p.action_hidden, members=p.ensemble).eval()
    sim = persim_agent.PersonalizedSimulator(fam.env_id, model, Normaliser(
        np.zeros(18), np.ones(18), np.full(18, 0.01)), fam.sample_agents(10, seed=0), p)
    starts, units = np.random.default_rng(0).normal(0, 0.1, (4, 18)), [1, 4, 4, 9]
    for bf16 in (False, True):
        ev = MPCAgent(sim, 0, ICEM(), bf16=bf16).evaluator
        planners = [ICEM(horizon=8, seed=i) for i in range(4)]
        alone = [MPCAgent(sim, u, ICEM(horizon=8, seed=i), bf16=bf16) for i, u in enumerate(units)]
        for _ in range(2):                            # the warm start carries over as alone
            ev.set_starts(starts, units)
            got = plan_together(planners, ev)
            want = [a.act(s) for a, s in zip(alone, starts)]
            np.testing.assert_allclose(np.stack(got), np.stack(want), atol=1e-6)
    with pytest.raises(ValueError, match="same settings"):
        plan_together([ICEM(horizon=8), ICEM(horizon=8, candidates=60), ICEM(), ICEM()], ev)
    with pytest.raises(ValueError, match="one per start set"):
        plan_together([ICEM()], ev)
    ev.set_start(starts[0])
    with pytest.raises(ValueError, match="set_starts"):
        plan_together([ICEM()], ev)


def test_lockstep_is_refused_where_it_cannot_apply(cartpole_model, capsys):
    with pytest.raises(ValueError, match="lockstep must be a positive integer, got 0"):
        RewardSettings(lockstep=0)
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "true-mpc",
                 "--lockstep", "4"]) == 2
    assert "lockstep plans episodes together in the learned simulator (planner 'mpc'), not with " \
        "planner 'true-mpc'" in capsys.readouterr().err


def test_the_learned_env_names_params_that_are_not_a_dict(cartpole_model):
    with pytest.raises(ValueError, match=r"params must be a dict of parameter names to values .* got list"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), params=[("force", 3.0)])
