import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def small_cartpole_run(tmp_path_factory, ensemble: int):
    """A Minari root with a 40-unit CartPole random dataset and a 3-epoch simulator saved from it
    (module fixtures build on it); returns (monkeypatch holding the root, root, model dir, sim)."""
    from persim_agent import api
    from persim_gym import datasets

    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    datasets.build("HeteroCartPole-v0", "random", 40, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=3,
                  ensemble=ensemble, dataset_id="persim/cartpole/random-v0")
    model = tmp_path_factory.mktemp("run") / "cartpole"
    sim.save(model)
    return mp, root, model, sim


@pytest.fixture(scope="module")
def cartpole_model(tmp_path_factory):
    """A 3-member simulator of the 40-unit CartPole dataset, built once per test module."""
    mp, _, path, _ = small_cartpole_run(tmp_path_factory, ensemble=3)
    yield path
    mp.undo()
