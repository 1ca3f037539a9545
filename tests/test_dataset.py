"""Dataset round trips, window padding, and refusal of truncated or foreign files."""

import shutil

import numpy as np
import pytest

from hgar_env.data import dataset


def make_episodes(lengths=(5, 3, 7)):
    episodes = []
    for e, n in enumerate(lengths):
        t = np.arange(n)
        episodes.append({
            "img": np.full((n, 4, 4, 3), e, np.uint8),
            "state": np.stack([np.full(n, e), t], axis=1).astype(np.float64),
            "action": np.stack([np.full(n, e), t], axis=1).astype(np.float32),
            "reward": t / 10.0,
        })
    return episodes


@pytest.fixture
def demo_path(tmp_path):
    meta = {"episode_seeds": np.array([10, 11, 12]), "episode_goal": np.arange(3) * 1.5}
    return dataset.write(tmp_path / "d.zarr", make_episodes(), meta, {"env_id": "HGAR-PushT-v0"})


def test_round_trip(demo_path):
    demos = dataset.load(demo_path)
    assert demos.n_episodes == 3 and demos.n_steps == 15
    np.testing.assert_array_equal(demos.episode_ends, [5, 8, 15])
    for e, ep in enumerate(make_episodes()):
        for key, value in ep.items():
            np.testing.assert_array_equal(demos.episode(e)[key], value)
            assert demos.data[key].dtype == value.dtype
    np.testing.assert_array_equal(demos.meta["episode_seeds"], [10, 11, 12])
    assert demos.attrs["env_id"] == "HGAR-PushT-v0" and demos.attrs["format"] == "hgar-demo"
    assert not list(demo_path.parent.glob(".d.zarr.tmp-*"))  # nothing left behind


def test_readable_by_plain_zarr_in_diffusion_policy_layout(demo_path):
    import zarr

    root = zarr.open_group(demo_path, mode="r")
    assert root.metadata.zarr_format == 2
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [5, 8, 15])
    assert root["data/img"].shape == (15, 4, 4, 3)


def test_windows_pad_at_episode_edges_and_never_cross(demo_path):
    demos = dataset.load(demo_path)
    w = dataset.Windows(demos, {"state": range(-2, 1), "action": range(0, 4), "episode_goal": []})
    assert len(w) == 15
    first = w.get(5)  # first step of episode 1
    np.testing.assert_array_equal(first["state"][:, 1], [0, 0, 0])  # repeats step 0 of its episode
    np.testing.assert_array_equal(first["state_is_pad"], [True, True, False])
    np.testing.assert_array_equal(first["action"][:, 0], [1, 1, 1, 1])  # never episode 0 or 2
    np.testing.assert_array_equal(first["action"][:, 1], [0, 1, 2, 2])
    np.testing.assert_array_equal(first["action_is_pad"], [False, False, False, True])
    assert first["episode_goal"] == 1.5
    batch = w.get(np.arange(15))
    assert batch["action"].shape == (15, 4, 2) and batch["state_is_pad"].shape == (15, 3)
    assert np.all(batch["action"][:, :, 0] == batch["state"][:, -1:, 0])  # same episode throughout
    sub = dataset.Windows(demos, {"action": [0]}, episodes=np.array([2]))
    assert len(sub) == 7 and np.all(sub.get(np.arange(7))["action"][:, 0, 0] == 2)
    with pytest.raises(KeyError, match="has no 'pixels'"):
        dataset.Windows(demos, {"pixels": [0]})


def test_refuses_missing_foreign_and_truncated(tmp_path, demo_path):
    import zarr

    with pytest.raises(dataset.DatasetError, match="no such dataset"):
        dataset.load(tmp_path / "nope.zarr")
    junk = tmp_path / "junk.zarr"
    junk.write_text("not a dataset")
    with pytest.raises(dataset.DatasetError, match="junk.zarr"):
        dataset.load(junk)
    foreign = zarr.open_group(tmp_path / "foreign.zarr", mode="w", zarr_format=2)
    foreign.create_array("data/action", data=np.zeros((3, 2)))
    with pytest.raises(dataset.DatasetError, match="foreign.zarr: not an hgar demonstration dataset"):
        dataset.load(tmp_path / "foreign.zarr")
    # truncated: the last episode's steps are gone from one array
    cut = tmp_path / "cut.zarr"
    shutil.copytree(demo_path, cut)
    root = zarr.open_group(cut, mode="r+")
    root["data/state"].resize((12, 2))
    with pytest.raises(dataset.DatasetError, match="cut.zarr: data/state has 12 steps"):
        dataset.load(cut)
    root["meta/episode_ends"][2] = 99
    with pytest.raises(dataset.DatasetError, match="cut.zarr: episode_ends"):
        dataset.load(cut)
    # a chunk file lost (zarr alone would read zeros in its place) or cut short
    lost = tmp_path / "lost.zarr"
    shutil.copytree(demo_path, lost)
    (lost / "data" / "img" / "0.0.0.0").unlink()
    with pytest.raises(dataset.DatasetError, match="lost.zarr: data/img lacks 1 of its 1 chunk files"):
        dataset.load(lost)
    chunk = demo_path / "data" / "state" / "0.0"
    chunk.write_bytes(chunk.read_bytes()[:10])
    with pytest.raises(dataset.DatasetError, match="d.zarr: unreadable or truncated"):
        dataset.load(demo_path)


def test_write_replaces_atomically(tmp_path, demo_path):
    dataset.write(demo_path, make_episodes((2,)), {}, {"env_id": "x"})
    assert dataset.load(demo_path).n_steps == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr"]


def test_an_array_without_its_metadata_is_refused_at_load(demo_path):
    (demo_path / "data" / "state" / ".zarray").unlink()
    with pytest.raises(dataset.DatasetError, match=r"d.zarr: data/state damaged: the array metadata \(.zarray\)"):
        dataset.load(demo_path)


def test_a_dataset_without_what_training_needs_is_refused_naming_it(demo_path):
    demos = dataset.load(demo_path)
    with pytest.raises(dataset.DatasetError, match="lacks data/keypoint, which lowdim training needs"):
        demos.require(["action", "keypoint"], "lowdim training")
