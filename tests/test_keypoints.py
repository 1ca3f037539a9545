"""The keypoint encoder of pixel policies (issue 51): its keypoints follow the image, its crops are one per
window, and a checkpoint with it trains, saves, loads, evaluates and fine-tunes like any policy."""

import numpy as np
import pytest
import torch

from hgar_env.data import dataset
from hgar_env.data.dataset import Demos
from hgar_policy.config import preset
from hgar_policy.data import TrainingData, camera_images
from hgar_policy.keypoints import STRIDE, KeypointEncoder, center_crop
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy
from hgar_policy.train import TrainArgs, _setup, train


def _object_image(top: int, left: int, size: int = 84) -> np.ndarray:
    """A black image with one 12 x 12 textured object whose top-left corner is at (top, left)."""
    image = np.zeros((size, size, 3), np.uint8)
    image[top : top + 12, left : left + 12] = np.random.default_rng(7).integers(60, 255, (12, 12, 3))
    return image


@pytest.mark.parametrize("dy, dx", [(0, 2 * STRIDE), (3 * STRIDE, 0), (-STRIDE, -2 * STRIDE)])
def test_the_keypoints_on_an_object_move_with_it_by_the_same_pixels(dy, dx):
    torch.manual_seed(0)
    encoder = KeypointEncoder(keypoints=32, crop=84).eval()
    encoder.softmax.log_temperature.data.fill_(np.log(0.02))  # sharp maps: each keypoint at its map's peak
    images = torch.as_tensor(np.stack([_object_image(36, 32), _object_image(36 + dy, 32 + dx)]))
    with torch.no_grad():
        xy, _ = encoder.pixel_keypoints(images)  # (2, K, 2) in pixels: x, y
        logits = encoder.softmax.maps(encoder.trunk(images.permute(0, 3, 1, 2).float() / 127.5 - 1)).flatten(2)
    attn = (logits / encoder.softmax.log_temperature.exp()).softmax(-1).view(2, 32, 21, 21)
    # the keypoints whose map sits on the object (nearly all its mass within the object's cells) in both
    on = (attn[0, :, 8:13, 7:12].sum((-1, -2)) > 0.99) & \
        (attn[1, :, 8 + dy // STRIDE : 13 + dy // STRIDE, 7 + dx // STRIDE : 12 + dx // STRIDE].sum((-1, -2)) > 0.99)
    assert int(on.sum()) >= 4  # a random trunk's maps: some peak on the object, the others on the background
    moved = xy[1, on] - xy[0, on]
    assert torch.allclose(moved, torch.tensor([float(dx), float(dy)]).expand_as(moved), atol=1.0)
    # and the tokens are those positions scaled to [-1, 1] over the crop
    tokens = encoder(images[:, None])  # (2, K, 2 + features)
    assert torch.allclose(tokens[..., :2], xy / 84 * 2 - 1, atol=1e-5)


def _coordinate_demos(n_steps=(10, 12), size=32) -> Demos:
    """Images whose pixels say where they are: channel 0 the row, 1 the column, 2 the step."""
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    T = sum(n_steps)
    img = np.stack([np.broadcast_to(rows, (T, size, size)), np.broadcast_to(cols, (T, size, size)),
                    np.broadcast_to(np.arange(T)[:, None, None], (T, size, size))], -1).astype(np.uint8)
    data = {"img": img, "state": np.zeros((T, 5)), "action": np.zeros((T, 2), np.float32)}
    return Demos(data=data, episode_ends=np.cumsum(n_steps), meta={}, attrs={})


def test_a_window_s_frames_share_one_random_crop_and_windows_draw_their_own():
    demos = _coordinate_demos()
    cfg = preset("tiny", obs_mode="pixels", image_size=32, patch_size=2, encoder="keypoints", crop_size=24,
                 instructions=("push",))
    stats = {"action": np.stack([np.zeros(2), np.ones(2)]), "agent_pos": np.stack([np.zeros(2), np.ones(2)])}
    tokens = np.zeros((len(demos.data["img"]), cfg.tokens_per_frame, cfg.token_dim), np.float32)
    data = TrainingData(demos, cfg, Normalizer.fit(stats), np.arange(2), tokens, [camera_images(demos, "pixels")])
    index = np.arange(len(data))
    crops = data.batch(index, rng=np.random.default_rng(0))["obs_images"].numpy()  # (B, To, 1, 24, 24, 3)
    assert crops.shape == (len(index), 2, 1, 24, 24, 3)
    corner = crops[:, :, 0, 0, 0, :2]  # (B, To, 2): the crop's top-left (row, column)
    assert (corner[:, 0] == corner[:, 1]).all()  # one crop over the window's frames
    assert len({tuple(c) for c in corner[:, 0]}) > 10  # and windows draw their own (9 x 9 corners possible)
    # each crop is the image's pixels at that corner: rows and columns run on from it, frames are their steps
    assert (crops[:, :, 0, :, :, 0] == corner[:, :, None, None, 0] + np.arange(24)[:, None]).all()
    assert (crops[:, :, 0, :, :, 1] == corner[:, :, None, None, 1] + np.arange(24)[None, :]).all()
    steps = data.windows.index[index]
    assert (crops[:, 1, 0, 0, 0, 2] == steps).all() and (crops[:, 0, 0, 0, 0, 2] <= steps).all()
    # without a generator (validation, and the policy at inference): the centre crop
    centre = data.batch(index[:3])["obs_images"].numpy()
    assert (centre[:, :, 0, 0, 0, :2] == 4).all()
    image = torch.as_tensor(demos.data["img"][:1])
    assert torch.equal(center_crop(image, 24)[0, 0, 0, :2], torch.tensor([4, 4], dtype=torch.uint8))


@pytest.fixture(scope="module")
def pixel_demos(tmp_path_factory):
    """Two short PushT-shaped episodes with 32 x 32 images."""
    rng = np.random.default_rng(0)
    episodes = []
    for n in (20, 24):
        t = np.arange(n, dtype=np.float64)
        state = np.stack([100 + 3 * t, 200 + t, 250 + 0 * t, 260 + 0 * t, 0.5 + 0 * t], axis=1)
        episodes.append({"img": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8), "state": state,
                         "keypoint": rng.uniform(50, 450, (n, 9, 2)), "action": (state[:, :2] + 5).astype(np.float32),
                         "reward": np.zeros(n)})
    meta = {"episode_seeds": np.arange(2), "episode_instruction": np.zeros(2, np.int64)}
    path = tmp_path_factory.mktemp("demos") / "d.zarr"
    return dataset.write(path, episodes, meta, {"env_id": "HGAR-PushT-v0", "instructions": ["push"]})


def test_pretraining_trains_the_encoder_with_the_policy_and_the_checkpoint_records_it(pixel_demos, tmp_path):
    args = dict(data=str(pixel_demos), obs_mode="pixels", encoder="keypoints", keypoints=4, patch_size=2, steps=3,
                vae_steps=2, vae_batch_size=4, batch_size=4, warmup=1, val_every=3, progress=False, proprio_dropout=0.5)
    trainer = _setup(TrainArgs(out=str(tmp_path / "setup"), **args), "cpu")
    before = {k: v.clone() for k, v in trainer.policy.net.obs_encoder.state_dict().items()}
    batch = trainer.train_data.batch(np.arange(4), rng=trainer.rng)
    assert batch["obs_images"].shape == (4, 2, 1, 28, 28, 3)  # 7/8 of 32, a multiple of 4
    for _ in range(3):  # the heads start at zero (their output, then their AdaLN): the third step reaches the trunk
        trainer.train_step()
    after = trainer.policy.net.obs_encoder.state_dict()
    assert all(not torch.equal(before[k], after[k]) for k in before if k.endswith("weight"))  # trained end to end
    result = train(TrainArgs(out=str(tmp_path / "run"), **args))
    assert result["steps"] == 3 and np.isfinite(result["val/action_l2"])
    policy = HGARPolicy.from_pretrained(tmp_path / "run" / "checkpoint")
    cfg = policy.cfg
    assert (cfg.encoder, cfg.keypoints, cfg.crop_size, cfg.proprio_dropout) == ("keypoints", 4, 28, 0.5)  # 7/8 of 32
    obs = {"pixels": np.zeros((32, 32, 3), np.uint8), "agent_pos": np.array([100.0, 100.0])}
    assert policy.select_action(obs, episode_start=True).shape == (2,)
    tokens, _ = policy.observation_inputs(torch.zeros(1, 2, 32, 32, 3, dtype=torch.uint8), torch.zeros(1, 2, 2))
    assert tokens.shape == (1, 2, 4, cfg.past_token_dim)
    # resumed to more steps: the same run goes on
    assert train(TrainArgs(out=str(tmp_path / "run"), **{**args, "steps": 4}, resume=True))["steps"] == 4


@pytest.fixture(scope="module")
def moving_block_demos(tmp_path_factory):
    """PushT-shaped episodes whose block moves across the image (a bright 6 x 6 square at its x, y)."""
    rng = np.random.default_rng(1)
    episodes = []
    for n in (30, 30, 30, 30):
        bx, by = rng.uniform(60, 450, 2)
        t = np.arange(n, dtype=np.float64)
        state = np.stack([100 + 0 * t, 200 + 0 * t, bx + 0 * t, by + 2 * t, rng.uniform(-3, 3) + 0.05 * t], axis=1)
        img = np.zeros((n, 32, 32, 3), np.uint8)
        for i, (x, y) in enumerate(state[:, 2:4] / 512 * 26):
            img[i, int(y) : int(y) + 6, int(x) : int(x) + 6] = 255
        episodes.append({"img": img, "state": state, "keypoint": rng.uniform(50, 450, (n, 9, 2)),
                         "action": (state[:, :2] + 5).astype(np.float32), "reward": np.zeros(n)})
    meta = {"episode_seeds": np.arange(4), "episode_instruction": np.zeros(4, np.int64)}
    path = tmp_path_factory.mktemp("demos") / "moving.zarr"
    return dataset.write(path, episodes, meta, {"env_id": "HGAR-PushT-v0", "instructions": ["push"]})


def test_the_auxiliary_state_loss_teaches_the_action_latent_where_the_block_is(moving_block_demos, tmp_path):
    from hgar_policy.data import object_state, zscore

    args = dict(data=str(moving_block_demos), obs_mode="pixels", encoder="keypoints", keypoints=4, patch_size=2,
                steps=60, vae_steps=2, vae_batch_size=4, batch_size=16, warmup=1, lr=1e-3, val_every=60,
                progress=False, aux_state=1.0, ema_decay=0.0)
    trainer = _setup(TrainArgs(out=str(tmp_path / "setup"), **args), "cpu")
    assert (trainer.policy.cfg.aux_state, trainer.policy.cfg.aux_state_dim) == (1.0, 4)  # block x, y, cos, sin
    demos = dataset.load(moving_block_demos)
    index = np.arange(5)
    batch = trainer.train_data.batch(index, rng=trainer.rng)
    steps = trainer.train_data.windows.get(index)["step"][:, -1]  # each window's current step
    np.testing.assert_allclose(batch["object_state"].numpy(), zscore(object_state(demos))[steps], atol=1e-6)
    losses = [float(trainer.train_step()[1]["loss_aux_state"]) for _ in range(60)]
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])  # read from the frames: the block moves, its image too
    trainer.checkpoint(tmp_path / "setup")
    policy = HGARPolicy.from_pretrained(tmp_path / "setup" / "checkpoint")
    assert policy.net.aux_head is not None and policy.cfg.aux_state_dim == 4
    obs = {"pixels": np.zeros((32, 32, 3), np.uint8), "agent_pos": np.array([100.0, 100.0])}
    assert policy.select_action(obs, episode_start=True).shape == (2,)  # it acts without any state
    with pytest.raises(ValueError, match="--aux-state and --cameras are for --obs-mode pixels"):
        TrainArgs(data=str(moving_block_demos), aux_state=1.0)
    with pytest.raises(ValueError, match="--aux-state must be 0 or more"):
        TrainArgs(data=str(moving_block_demos), obs_mode="pixels", aux_state=-1.0)


def test_an_aloha_object_state_holds_each_body_s_position_heading_and_the_task_s_joints():
    from hgar_policy.data import object_state

    yaw = np.array([0.0, np.pi / 2, 3.0])
    pose = np.stack([0.1 + 0 * yaw, 0.2 + 0 * yaw, 0.03 + 0 * yaw, np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    slide = np.array([[0.0], [-0.05], [-0.1]])
    state = np.concatenate([np.zeros((3, 7)), pose, slide], 1)
    convention = ("agent_pos (7: waist, ...) then environment_state (toy_x, toy_y, toy_z, toy_qw, toy_qx, toy_qy, toy_qz, "
                  "drawer_slide)")
    demos = Demos(data={"state": state, "agent_pos": np.zeros((3, 7))}, episode_ends=np.array([3]), meta={},
                  attrs={"state_convention": convention})
    got = object_state(demos)
    want = np.concatenate([pose[:, :3], np.stack([np.cos(yaw), np.sin(yaw), np.cos(2 * yaw), np.sin(2 * yaw)], 1), slide], 1)
    np.testing.assert_allclose(got, want, atol=1e-12)
    with pytest.raises(ValueError, match="names 8 environment_state columns, its state holds 7"):
        object_state(Demos(data={"state": state[:, :-1], "agent_pos": np.zeros((3, 7))}, episode_ends=np.array([3]),
                           meta={}, attrs={"state_convention": convention}))


def test_hidden_joints_leave_the_policy_blind_to_them():
    torch.manual_seed(0)
    cfg = preset("tiny", obs_mode="pixels", image_size=32, patch_size=2, instructions=("push",), proprio_dropout=0.5)
    policy = HGARPolicy(cfg, Normalizer.fit({"action": np.zeros((2, 2)), "agent_pos": np.zeros((2, 2))})).eval()
    tokens, text = torch.randn(2, 2, cfg.tokens_per_frame, cfg.token_dim), policy.text(["push", "push"])
    agents = torch.randn(2, 2, 2), torch.randn(2, 2, 2)
    hide = torch.tensor([True, False])
    z = [policy.net.encode(tokens, text, a, hide_agent=hide)[0] for a in agents]
    assert torch.allclose(z[0][0], z[1][0])  # the hidden row reads no joints
    assert not torch.allclose(z[0][1], z[1][1])  # the other does


def test_the_encoder_options_refuse_what_they_cannot_do(pixel_demos, tmp_path):
    with pytest.raises(ValueError, match="--encoder, --proprio-dropout, --aux-state and --cameras are for --obs-mode pixels"):
        TrainArgs(data=str(pixel_demos), encoder="keypoints")
    with pytest.raises(ValueError, match="--crop must be 0 or a positive multiple of 4"):
        TrainArgs(data=str(pixel_demos), obs_mode="pixels", encoder="keypoints", crop=30)
    with pytest.raises(ValueError, match="--crop 36 is larger than the dataset's 32 x 32 images"):
        train(TrainArgs(data=str(pixel_demos), out=str(tmp_path / "r"), obs_mode="pixels", encoder="keypoints", crop=36,
                        progress=False))
    with pytest.raises(ValueError, match="the keypoint encoder reads images"):
        preset("tiny", obs_mode="lowdim", encoder="keypoints")
    encoder = KeypointEncoder(4, 28)
    with pytest.raises(ValueError, match="takes 28 x 28 crops, got 32 x 32"):
        encoder(torch.zeros(1, 1, 32, 32, 3))


def test_a_keypoint_policy_fine_tunes_with_dppo_and_evaluates(tmp_path):
    from test_eval_defaults import CHECKPOINTS, _checkpoint

    from finetune.train import FinetuneArgs
    from finetune.train import train as finetune
    from hgar_policy.evaluation.evaluate import evaluate

    _checkpoint(tmp_path / "pre", **CHECKPOINTS["aloha-mouse-pixels-keypoints"])
    result = finetune(FinetuneArgs(algo="dppo", checkpoint=str(tmp_path / "pre"), out=str(tmp_path / "ft"), iterations=1,
                                   frames_per_batch=4, num_envs=2, epochs=1, minibatch=4, critic_warmup=0, eval_every=1,
                                   eval_episodes=1, max_episode_steps=16, progress=False))
    assert result["iterations"] == 1
    tuned = HGARPolicy.from_pretrained(tmp_path / "ft" / "checkpoint")
    pre = HGARPolicy.from_pretrained(tmp_path / "pre")
    assert tuned.cfg.encoder == "keypoints"
    before, after = pre.state_dict(), tuned.state_dict()
    encoder = [k for k in before if ".obs_encoder." in k]
    assert encoder and all(torch.equal(after[k], before[k]) for k in encoder)  # the refiner learns, not the eyes
    assert any(not torch.equal(after[k], before[k]) for k in before if ".fine_head." in k)
    assert evaluate(tuned, "aloha-mouse", 1, videos=0, progress=False, max_episode_steps=8)["metrics"]["episodes"] == 1
