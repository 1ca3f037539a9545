"""``hgar export --format minari``: Minari reads the dataset back, its episodes are ours, and its
environment is our registered env."""

import gymnasium as gym
import numpy as np
import pytest

from hgar_env.data import dataset
from hgar_env.data.collect import collect
from hgar_env.data.export import ExportArgs, export_minari

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "pm.zarr"
    collect("pusht-m", 2, out, progress=False)
    return out


def test_minari_reads_our_episodes_and_recovers_our_env(demos, tmp_path, monkeypatch):
    root = tmp_path / "minari"
    dataset_id = export_minari(ExportArgs(data=str(demos), out=str(root), progress=False))
    assert dataset_id == "hgar/pusht-m/expert-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    loaded = minari.load_dataset(dataset_id)
    ours = dataset.load(demos)
    assert loaded.total_episodes == 2 and loaded.total_steps == ours.n_steps
    for i, ep in enumerate(loaded.iterate_episodes()):
        mine = ours.episode(i)
        np.testing.assert_array_equal(ep.actions, mine["action"])
        assert len(ep.observations) == len(mine["action"]) + 1 and ep.terminations[-1]  # success terminates
        # the state observation: agent, block (x, y, angle), then PushT-M's goal, as the dataset records them
        np.testing.assert_allclose(ep.observations[:-1, :5], mine["state"], atol=1e-9)
        np.testing.assert_allclose(ep.observations[:-1, 5:], mine["goal_state"], atol=1e-9)
    env = loaded.recover_environment()
    assert env.spec.id == "HGAR-PushT-M-v0" and env.unwrapped.obs_type == "state"
    first = next(loaded.iterate_episodes([0]))
    np.testing.assert_array_equal(env.reset(seed=int(ours.meta["episode_seeds"][0]))[0], first.observations[0])


def test_an_existing_export_is_refused_and_a_replay_that_diverges_is_named(demos, tmp_path):
    root = tmp_path / "minari"
    export_minari(ExportArgs(data=str(demos), out=str(root), progress=False))
    with pytest.raises(ValueError, match="already holds the Minari dataset hgar/pusht-m/expert-v0; pass --overwrite"):
        export_minari(ExportArgs(data=str(demos), out=str(root), progress=False))
    export_minari(ExportArgs(data=str(demos), out=str(root), progress=False, overwrite=True))
    from hgar_env.data.export import replay

    ep = dataset.load(demos).episode(0)
    env = gym.make("HGAR-PushT-M-v0", obs_type="state")
    with pytest.raises(ValueError, match="the replay of seed 1 ended .*without the recorded success|ended at step"):
        replay(env, 1, ep["action"], True)  # another seed's start: the recorded actions do not finish it


def test_minari_reads_an_aloha_export_with_its_stages_env(tmp_path, monkeypatch):
    out = tmp_path / "mouse.zarr"
    collect("aloha-mouse", 1, out, progress=False)
    root = tmp_path / "minari"
    dataset_id = export_minari(ExportArgs(data=str(out), out=str(root), progress=False))
    assert dataset_id == "hgar/aloha-mouse/expert-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    loaded = minari.load_dataset(dataset_id)
    ours = dataset.load(out)
    ep, mine = next(loaded.iterate_episodes()), ours.episode(0)
    np.testing.assert_array_equal(ep.actions, mine["action"])
    # obs_type "state": joints and object state, which our data/state holds side by side
    np.testing.assert_array_equal(ep.observations["agent_pos"][:-1], mine["agent_pos"])
    np.testing.assert_array_equal(np.concatenate([ep.observations["agent_pos"], ep.observations["environment_state"]],
                                                 axis=1)[:-1], mine["state"])
    assert ep.terminations[-1] and loaded.recover_environment().spec.id == "HGAR-AlohaMouse-v0"


def test_minari_reads_a_pusht_export(tmp_path, monkeypatch):
    out = tmp_path / "pusht.zarr"
    collect("pusht", 1, out, progress=False)
    dataset_id = export_minari(ExportArgs(data=str(out), out=str(tmp_path / "minari"), progress=False))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    loaded, mine = minari.load_dataset(dataset_id), dataset.load(out).episode(0)
    ep = next(loaded.iterate_episodes())
    np.testing.assert_array_equal(ep.actions, mine["action"])
    np.testing.assert_allclose(ep.observations[:-1], mine["state"], atol=1e-9)  # agent, block (x, y, angle)
    assert dataset_id == "hgar/pusht/expert-v0" and loaded.recover_environment().spec.id == "HGAR-PushT-v0"
