"""SimVecEnv (SB3 VecEnv over the batched learned simulator), policies trained in it, thread
defaults, and PersonalizedSim-v0 as a picklable, forkable Gymnasium env."""

import json
import multiprocessing
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

import persim_agent  # noqa: F401  (registers PersonalizedSim-v0)
from persim_agent import policy_training
from persim_agent.cli import build_parser, main
from persim_agent.hardware import resolve_threads
from persim_agent.simulator import PersonalizedSimulator
from persim_agent.vec_env import SimVecEnv, agent_feature_table
from persim_gym.policies import quiet_logger


def test_each_sub_env_steps_its_own_unit_and_member(cartpole_model):
    venv = SimVecEnv(cartpole_model, units=[1, 2, 3], num_envs=12, seed=0)
    obs = venv.reset()
    assert obs.shape == (12, 4) and venv.observation_space.contains(obs[0])
    units, members = venv._unit.numpy().copy(), venv._members.numpy().copy()
    assert list(units) == [1, 2, 3] * 4                              # taken in turn
    actions = np.arange(12) % 2
    nxt, reward, done, infos = venv.step(actions)
    sim = PersonalizedSimulator.load(cartpole_model)
    alone = sim.predict(units, obs, actions)[members, np.arange(12)]  # each row's member, unbatched
    live = ~done
    assert np.allclose(nxt[live], alone[live], atol=1e-5)
    assert np.all(reward[live] == 1.0) and reward.dtype == np.float32


def test_every_unit_gets_episodes_with_fewer_envs_than_units(cartpole_model):
    venv = SimVecEnv(cartpole_model, units=range(10), num_envs=4, horizon=1, seed=0)
    seen = set(venv._unit.tolist()) if venv.reset() is not None else set()
    for _ in range(3):
        venv.step(np.zeros(4, dtype=np.int64))
        seen |= set(venv._unit.tolist())
    assert seen == set(range(10))


def test_episodes_reset_in_the_same_step_as_sb3_expects(cartpole_model):
    venv = SimVecEnv(cartpole_model, units=0, num_envs=16, horizon=3, seed=1)
    venv.reset()
    for t in range(3):
        obs, _, done, infos = venv.step(np.zeros(16, dtype=np.int64))
    assert done.all()                                 # every episode cut at 3 steps, none fell yet:
    assert all(i["TimeLimit.truncated"] for i in infos)      # truncations, so that SB3 bootstraps
    assert all(i["terminal_observation"].shape == (4,) for i in infos)
    assert not np.array_equal(obs, np.stack([i["terminal_observation"] for i in infos]))
    assert np.abs(obs).max() <= 0.05 + 1e-6           # fresh starts from the real env's


def test_penalty_halting_and_agent_features(cartpole_model):
    venv = SimVecEnv(cartpole_model, units=[0, 4], num_envs=8, uncertainty_penalty=0.5,
                     max_disagreement=1e-6, halt_penalty=2.0, agent_features=True, seed=0)
    obs = venv.reset()
    table = agent_feature_table(venv.sim)
    assert obs.shape == (8, 4 + table.shape[1])
    assert np.allclose(obs[0, 4:], table[0]) and np.allclose(obs[1, 4:], table[4])
    _, reward, done, infos = venv.step(np.ones(8, dtype=np.int64))
    dis = np.array([i["disagreement"] for i in infos])
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)   # halted: disagreement > 1e-6
    assert np.allclose(reward, 1.0 - 0.5 * dis - 2.0, atol=1e-4)


def test_bad_options_are_refused_in_one_line(cartpole_model):
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        SimVecEnv(cartpole_model, units=0, num_envs=0)
    with pytest.raises(ValueError, match="assign must be one of cycle, sample"):
        SimVecEnv(cartpole_model, units=0, assign="round")
    with pytest.raises(ValueError, match="unknown unit 40"):
        SimVecEnv(cartpole_model, units=[0, 40])
    with pytest.raises(ValueError, match="max_disagreement must be a finite number > 0 or None, got True"):
        SimVecEnv(cartpole_model, units=0, max_disagreement=True)
    venv = SimVecEnv(cartpole_model, units=0, num_envs=2)
    venv.reset()
    with pytest.raises(ValueError, match=r"actions must be 2 integers in \[0, 2\)"):
        venv.step(np.array([0, 2]))
    with pytest.raises(ValueError, match=r"actions must be 2 integers \(one per env\), got shape \(1,\)"):
        venv.step(np.array([0]))


def test_sb3_trains_on_it_with_its_wrappers(cartpole_model):
    venv = VecMonitor(VecNormalize(SimVecEnv(cartpole_model, units=range(10), num_envs=64, seed=0)))
    agent = PPO("MlpPolicy", venv, n_steps=8, batch_size=128, n_epochs=1, seed=0, device="cpu")
    quiet_logger(agent).learn(1024)
    assert agent.num_timesteps >= 1024 and len(agent.ep_info_buffer) > 0


def test_policy_train_cli_one_policy_for_many_units(cartpole_model, tmp_path, capsys):
    out = tmp_path / "many.zip"
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "5-9", "--recipe",
                 "ppo-batched", "--n-envs", "64", "--set", "n_steps=8", "--set", "batch_size=256",
                 "--agent-features", "--steps", "2048", "--eval-units", "0,1", "--episodes", "2",
                 "--out", str(out), "--tensorboard", str(tmp_path / "tb")]) == 0
    text = capsys.readouterr().out
    assert "ppo (ppo-batched, 64 envs)" in text and "units 5-9" in text and "(2 episodes)" in text
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["units"] == [5, 6, 7, 8, 9] and card["hyperparameters"]["n_steps"] == 8
    assert [r["unit"] for r in card["results"]] == [0, 1]
    assert all(len(r["returns"]) == 2 for r in card["results"])
    assert card["ms_per_action"] > 0 and not out.with_suffix(".ckpt.pt").exists()
    assert card["simulator_options"]["standardise"] is True          # the batched recipes' choice
    assert list((tmp_path / "tb").glob("many_1/events.out.tfevents.*"))  # SB3's TensorBoard log
    js = tmp_path / "r.json"                   # scored again as a planner: the same observations
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3",
                 "--policy-file", str(out),
                 "--units", "0", "--episodes", "2", "--json", str(js)]) == 0
    again = json.loads(js.read_text())["units"][0]
    assert 8 <= again["mean_return"] <= 200 and again["episodes"] == 2
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "1", "--recipe",
                 "sac-batched", "--algo", "ppo", "--steps", "8", "--out", str(tmp_path / "x.zip")]) == 2
    assert "recipe sac-batched trains sac, not ppo" in capsys.readouterr().err


def test_an_interrupted_training_resumes_from_its_weights_only_checkpoint(cartpole_model, tmp_path,
                                                                          monkeypatch):
    out = tmp_path / "pi.zip"
    kwargs = dict(recipe="ppo", n_envs=4, hyperparameters={"n_steps": 16, "batch_size": 32},
                  eval_episodes=1, checkpoint_every=64)
    step_wait, calls = SimVecEnv.step_wait, []

    def interrupted(self):
        calls.append(1)
        if len(calls) == 40:
            raise KeyboardInterrupt
        return step_wait(self)
    monkeypatch.setattr(SimVecEnv, "step_wait", interrupted)
    with pytest.raises(KeyboardInterrupt):
        policy_training.train_in_simulator(cartpole_model, 2, steps=256, out=out, **kwargs)
    monkeypatch.setattr(SimVecEnv, "step_wait", step_wait)
    state_text = out.with_suffix(".ckpt.json").read_text()
    saved = json.loads(state_text)
    assert 64 <= saved["num_timesteps"] < 160 and not out.exists()
    with pytest.raises(ValueError, match="made with other settings"):
        policy_training.train_in_simulator(cartpole_model, 3, steps=256, out=out, resume=True, **kwargs)
    card = policy_training.train_in_simulator(cartpole_model, 2, steps=256, out=out, resume=True, **kwargs)
    assert card["num_timesteps"] >= 256 and out.exists() and not out.with_suffix(".ckpt.pt").exists()
    # a checkpoint that is a pickle is not unpickled
    marker = tmp_path / "ran"
    torch_pt, state = out.with_suffix(".ckpt.pt"), out.with_suffix(".ckpt.json")

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))
    torch_pt.write_bytes(pickle.dumps(Payload()))
    state.write_text(state_text)
    with pytest.raises(ValueError, match="pi.ckpt.pt is not a policy checkpoint"):
        policy_training.train_in_simulator(cartpole_model, 2, steps=256, out=out, resume=True, **kwargs)
    assert not marker.exists()


def test_a_recipe_for_the_wrong_action_space_is_refused(cartpole_model, tmp_path):
    with pytest.raises(ValueError, match="algo must be one of ppo, dqn for this action space, got 'sac'"):
        policy_training.train_in_simulator(cartpole_model, 0, recipe="sac-batched", steps=8,
                                           out=tmp_path / "x.zip")
    with pytest.raises(ValueError, match="recipe must be one of ppo, dqn"):
        policy_training.train_in_simulator(cartpole_model, 0, recipe="best", steps=8)


def test_threads_default_to_one_and_follow_the_flag_anywhere(monkeypatch):
    monkeypatch.delenv("PERSIM_THREADS", raising=False)
    assert resolve_threads() == 1
    monkeypatch.setenv("PERSIM_THREADS", "2")
    assert resolve_threads() == 2 and resolve_threads(3) == 3
    parser = build_parser()
    assert parser.parse_args(["train", "--threads", "2", "--dataset", "d", "--out", "o"]).threads == 2
    assert parser.parse_args(["--threads", "3", "eval", "predict", "--model", "m"]).threads == 3
    assert parser.parse_args(["eval", "predict", "--model", "m", "--threads", "4"]).threads == 4
    monkeypatch.setenv("PERSIM_THREADS", "two")
    with pytest.raises(ValueError, match=r"\$PERSIM_THREADS must be a positive integer .* got 'two'"):
        resolve_threads()


def test_cli_sets_the_thread_count(monkeypatch, capsys):
    before = torch.get_num_threads()
    try:
        monkeypatch.delenv("PERSIM_THREADS", raising=False)
        assert main(["envs"]) == 0 and torch.get_num_threads() == 1
        monkeypatch.setenv("PERSIM_THREADS", "0")
        assert main(["envs"]) == 2
        assert "$PERSIM_THREADS must be a positive integer" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)


def test_personalized_sim_pickles_and_runs_in_forked_workers(cartpole_model):
    env = gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=3)
    obs, _ = env.reset(seed=0)
    copy = pickle.loads(pickle.dumps(env))
    assert np.array_equal(copy.reset(seed=0)[0], obs)
    assert np.array_equal(copy.step(1)[0], env.step(1)[0])
    before = torch.get_num_threads()
    torch.set_num_threads(2)                       # the parent ran torch on two threads ...
    try:
        torch.randn(512, 512) @ torch.randn(512, 512)
        venv = gym.make_vec("PersonalizedSim-v0", num_envs=2, vectorization_mode="async",
                            vector_kwargs={"context": "fork"}, model=str(cartpole_model), unit=3)
        try:                                       # ... and forked workers still step
            assert venv.reset(seed=0)[0].shape == (2, 4)
            assert venv.step(np.ones(2, dtype=np.int64))[1].tolist() == [1.0, 1.0]
        finally:
            venv.close()
    finally:
        torch.set_num_threads(before)
    assert "fork" in multiprocessing.get_all_start_methods()


def test_a_num_envs_beyond_memory_is_refused_before_allocating(cartpole_model):
    with pytest.raises(ValueError, match=r"num_envs=10000000000 would need about \d+\.\d GiB"):
        SimVecEnv(cartpole_model, [0], num_envs=10**10)


def test_the_learned_vector_env_ends_episodes_at_the_shorter_of_horizon_and_max_episode_steps(cartpole_model):
    """The twentieth hostile run: `make_vec(..., horizon=50, max_episode_steps=10)` never truncated at
    step 10 (it took `horizon or max_episode_steps`), while the single env did."""
    for horizon, limit, ends in ((50, 10, 10), (10, 50, 10), (None, 7, 7)):
        env = gym.make_vec("PersonalizedSim-v0", num_envs=2, model=str(cartpole_model), unit=0, member="mean",
                           start="unit", horizon=horizon, max_episode_steps=limit)
        env.reset(seed=0)
        truncated = [bool(env.step(np.array([0, 1]))[3].any()) for _ in range(ends)]
        assert truncated == [False] * (ends - 1) + [True], (horizon, limit, truncated)
    with pytest.raises(ValueError, match="max_episode_steps must be a positive integer or None, got 0"):
        gym.make_vec("PersonalizedSim-v0", num_envs=2, model=str(cartpole_model), unit=0, max_episode_steps=0)
