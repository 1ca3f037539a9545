"""``hgar finetune --algo qc``: an off-policy chunk critic that corrects and picks the refiner's chunks.

Q-chunking (Li et al. 2025) and ResFiT (Ankile et al. 2025) on this library's chunk-level MDP
(``finetune.chunk_env``: one step = one executed chunk), with RLPD's critic and replay (Ball et al. 2023):

- **actor**: at each call the frozen pretrained refiner samples N chunks (one backbone pass, N chains
  batched; ``HGARModel.predict(samples=N)``); a residual (``hgar_policy.critic.ChunkResidual``, at most
  ``residual_scale`` per normalised action element, zero at the start) corrects each one's executed
  actions; with N > 1 the critic's ensemble mean picks one. The refiner's weights are not changed, so
  every executed chunk stays within ``residual_scale`` of one the pretrained policy would run. During the
  critic-only warm-up the first sample runs, with the residual's exploration noise. With a refiner
  rate (``--refiner-lr``), the refiner itself learns instead of staying frozen (below).
- **critic**: an ensemble of LayerNorm MLPs Q(features, chunk) (``hgar_policy.critic.ChunkCritic``),
  trained by TD on the chunk's reward: y = r + gamma (1 - terminated) max_j min_{2 members} Q'(s', a'_j),
  a'_j the target residual's correction (with TD3's clipped smoothing noise) of the N candidates the
  actor sampled at s' (stored with the transition, so an update runs no diffusion), Q' a Polyak-averaged
  target ensemble, the min over two random members (REDQ's, as RLPD does).
- **residual**: TD3's deterministic policy gradient, every ``actor_every`` critic updates: maximise the
  ensemble's mean Q of the corrected chunk at the replay's states and base chunks.
- **replay**: torchrl replay buffers, one of the pretraining demonstrations replayed through the chunk
  env (their rewards, flags and the base's candidates computed once), one of the online chunks; every
  batch draws ``demo_share`` of its rows from the first (RLPD's symmetric sampling).
- **refiner** (``--refiner-lr`` > 0; PA-RL's policy update, Sobol Mark et al. 2024): every
  ``actor_every`` critic updates after the warm-up, one step of the fine head's own denoising loss
  toward, at the batch's states, the candidate the critic rates highest among those the refiner sampled
  there (``distill_loss``); exploration is then the refiner's own sampling, and what improves is the
  refiner ``hgar eval`` runs.
- **update-to-data**: ``utd`` critic updates per collected chunk; features are computed once per chunk
  at collection (the backbone is frozen), so an update costs a few small matmuls.

The fine-tuned checkpoint is the pretrained policy with the residual (and, with N > 1, the critic and
``select_samples``) in its config and weights; ``hgar eval``, SB3 and torchrl run it as any policy.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
from tensordict import TensorDict, TensorDictBase

from hgar_env.data import dataset
from hgar_env.errors import UserError
from hgar_policy.critic import ChunkCritic, ChunkResidual, feature_dim, features
from hgar_policy.memory import MemoryBank
from hgar_policy.policy import HGARPolicy

TARGET_MEMBERS = 2  # members the TD target takes its min over (REDQ, RLPD)
DISTILL_KEYS = ("horizons", "refiner_cond")  # what the replay keeps for distill_loss
COND_DTYPE = torch.bfloat16  # the replay's copy of the refiner's conditioning (H x D a row): half float32's memory


class CandidateActor(nn.Module):
    """Collection's actor over chunk-env observations (the module docstring): N chunks from the policy's
    sampler, each corrected by the residual with exploration noise ``explore`` (in units of its scale),
    the critic's pick (``greedy``) or the first (the warm-up). Writes ``action`` (Ta, Da) absolute, and for
    the replay ``features`` (F,), ``candidates`` (N, C) as sampled, ``base`` (C,) the picked one as sampled
    and ``chunk`` (C,) as executed, normalised (C = Ta x Da)."""

    def __init__(self, policy: HGARPolicy, critic: ChunkCritic, residual: ChunkResidual | None, samples: int,
                 explore: float = 0.0, distill: bool = False, spread: float = 0.0):
        super().__init__()
        if not policy.cfg.use_iaar:
            raise UserError("this checkpoint has no refiner (use_iaar is off): there is nothing to sample chunks from")
        if residual is None and samples < 2:
            raise UserError("with no residual (--residual-scale 0) best-of-N is all qc learns: give --samples 2 or more")
        if spread and samples < 2:
            raise UserError("--candidate-spread moves best-of-N's candidates apart: give --samples 2 or more")
        self.policy, self.cfg, self.samples, self.explore = policy.eval(), policy.cfg, samples, explore
        self.spread = spread  # the candidates after the first moved apart (hgar_policy.model.candidate_offsets)
        self.distill = distill  # also keep what distillation into the refiner reads (``distill_loss``)
        self._learned = [critic, residual]  # a list, not submodules: trained and saved by the run
        self.greedy = False
        for p in policy.parameters():
            p.requires_grad_(False)

    def candidates(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations (B rows) -> (features (B, F), candidates (B, N, C) as sampled, normalised)."""
        out = self.sample(td)
        return out["features"], out["candidates"]

    @torch.no_grad()
    def sample(self, td: TensorDictBase) -> dict:
        """Observations (B rows) -> ``features`` (B, F), ``candidates`` (B, N, C) (executed steps) and
        ``horizons`` (B, N, H x Da) (whole chunks) as sampled, normalised, and ``refiner_cond`` (B, H, D),
        the fine head's conditioning (IAAR's refined latent)."""
        pol, cfg = self.policy, self.cfg
        if cfg.obs_mode == "lowdim":
            tokens, agent = pol.observation_inputs(td["observation"])
        else:
            tokens, agent = pol.observation_inputs(td["pixels"], td["agent_pos"])
        bank = MemoryBank.from_state(td["bank_entries"], td["bank_count"], cfg.bank_strategy) if cfg.use_bank else None
        out = pol.net.predict(tokens, pol.instruction_inputs(tokens.shape[0], tokens.device), agent, bank=bank,
                              samples=self.samples, spread=self.spread)
        action = out["action"] if self.samples > 1 else out["action"][:, None]
        return {"features": features(cfg, tokens, agent, out["summary"]),
                "candidates": action[:, :, : cfg.n_action_steps].flatten(2), "horizons": action.flatten(2),
                "refiner_cond": out["action_latent"]}

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            return self.forward(tensordict.unsqueeze(0)).squeeze(0)
        td = tensordict
        critic, residual = self._learned
        sampled = self.sample(td)
        feats, cands = sampled["features"], sampled["candidates"]
        if self.distill:
            td["horizons"], td["refiner_cond"] = sampled["horizons"], sampled["refiner_cond"].to(COND_DTYPE)
        corrected = residual(feats[:, None], cands, noise=self.explore) if residual is not None else cands
        rows = torch.arange(cands.shape[0], device=cands.device)
        pick = critic.select(feats, corrected) if self.greedy and self.samples > 1 else torch.zeros_like(rows)
        td["features"], td["candidates"], td["base"], td["chunk"] = feats, cands, cands[rows, pick], corrected[rows, pick]
        shaped = td["chunk"].view(-1, self.cfg.n_action_steps, self.cfg.action_dim)
        td["action"] = self.policy.normalizer.unnormalize("action", shaped)
        return td


def make_critic(cfg, members: int, width: int) -> ChunkCritic:
    return ChunkCritic(feature_dim(cfg), cfg.n_action_steps * cfg.action_dim, members, width)


def make_residual(cfg, scale: float, width: int) -> ChunkResidual | None:
    return ChunkResidual(feature_dim(cfg), cfg.n_action_steps * cfg.action_dim, scale, width) if scale else None


def transitions(batch: TensorDictBase, actor: CandidateActor) -> TensorDict:
    """A collected batch (envs, T) -> flat replay rows: features, chunk, reward, terminated, and the next
    state's features and candidates, taken from the next row of the same env, or sampled at the next
    observation where the env's episode was cut by the time limit or the batch ended there."""
    feats, cands, after = batch["features"], batch["candidates"], batch["next"]
    terminated = after["terminated"].reshape(feats.shape[:2])
    done = after["done"].reshape(feats.shape[:2])
    next_feats, next_cands = torch.zeros_like(feats), torch.zeros_like(cands)
    next_feats[:, :-1], next_cands[:, :-1] = feats[:, 1:], cands[:, 1:]
    need = done.clone()
    need[:, -1] = True
    need &= ~terminated  # a terminal state's value is 0: nothing to sample there
    if need.any():
        next_feats[need], next_cands[need] = actor.candidates(after[need])
    rows = {"features": feats, "base": batch["base"], "chunk": batch["chunk"], "reward": after["reward"].reshape(feats.shape[:2]).float(),
            "terminated": terminated, "next_features": next_feats, "next_candidates": next_cands}
    rows.update({k: batch[k] for k in DISTILL_KEYS if k in batch.keys()})
    return TensorDict(rows, feats.shape[:2]).reshape(-1)


def distill_loss(policy: HGARPolicy, critic: ChunkCritic, residual: ChunkResidual | None,
                 batch: TensorDictBase) -> tuple[torch.Tensor, dict]:
    """PA-RL's policy update (Sobol Mark et al. 2024) on the refiner: at each of the batch's states, of the
    chunks the refiner sampled there (``horizons``, stored when the state was collected or replayed), the
    one the critic's ensemble mean rates highest (corrected by the residual, as it would run) becomes the
    fine head's denoising target, its whole horizon, on the state's stored conditioning. Only the fine
    head learns; what it samples next is what the critic preferred. Returns the loss and its statistics."""
    cfg = policy.cfg
    horizons = batch["horizons"]
    B, N = horizons.shape[:2]
    with torch.no_grad():
        executed = horizons[..., : cfg.n_action_steps * cfg.action_dim]
        if residual is not None:
            executed = residual(batch["features"][:, None], executed)
        pick = critic.select(batch["features"], executed)
        target = horizons[torch.arange(B, device=horizons.device), pick].view(B, cfg.horizon, cfg.action_dim)
    weight = torch.ones(B, cfg.horizon, 1, device=target.device)
    loss = policy.net.fine_loss(target, batch["refiner_cond"].float(), weight)
    return loss, {"distill_loss": float(loss.detach())}


def critic_loss(critic: ChunkCritic, target: ChunkCritic, target_residual: ChunkResidual | None, batch: TensorDictBase,
                gamma: float, smoothing: float = 0.2, smoothing_clip: float = 0.5) -> tuple[torch.Tensor, dict]:
    """The TD loss of every member on ``batch`` (the module docstring), and its statistics; ``smoothing``
    and its clip are TD3's target noise, in units of the residual's scale."""
    with torch.no_grad():
        members = torch.randperm(target.members)[:TARGET_MEMBERS]
        nxt = batch["next_candidates"]
        if target_residual is not None:
            nxt = target_residual(batch["next_features"][:, None], nxt, noise=smoothing, noise_clip=smoothing_clip)
        q_next = target(batch["next_features"][:, None], nxt, members)  # (2, B, N)
        v_next = q_next.min(0).values.max(-1).values
        y = batch["reward"] + gamma * (~batch["terminated"]).float() * v_next
    q = critic(batch["features"], batch["chunk"])  # (E, B)
    loss = ((q - y) ** 2).mean()
    return loss, {"q": float(q.detach().mean()), "target": float(y.mean()), "td_mse": float(loss.detach())}


def residual_loss(critic: ChunkCritic, residual: ChunkResidual, batch: TensorDictBase) -> torch.Tensor:
    """TD3's actor loss: minus the ensemble's mean Q of the corrected base chunks at the batch's states."""
    return -critic(batch["features"], residual(batch["features"], batch["base"])).mean()


@torch.no_grad()
def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)


class MixedReplay:
    """The demonstrations' and the online chunks' torchrl replay buffers; ``sample`` draws
    ``round(demo_share x batch)`` rows from the first and the rest from the second (all from the
    demonstrations while no online chunk exists)."""

    def __init__(self, demos: TensorDict, capacity: int, batch: int, demo_share: float, device="cpu"):
        from torchrl.data import LazyTensorStorage, ReplayBuffer

        if not 0 <= demo_share <= 1:
            raise UserError(f"demo_share must lie in [0, 1], got {demo_share}")
        self.batch, self.demo_share = batch, demo_share
        self.demos = ReplayBuffer(storage=LazyTensorStorage(max(1, len(demos)), device=device))
        if len(demos):
            self.demos.extend(demos)
        self.online = ReplayBuffer(storage=LazyTensorStorage(capacity, device=device))

    def split(self) -> tuple[int, int]:
        """Rows from the demonstrations and from the online chunks in one batch."""
        if len(self.online) == 0:
            return self.batch, 0
        if len(self.demos) == 0:
            return 0, self.batch
        n = int(round(self.demo_share * self.batch))
        return n, self.batch - n

    def sample(self) -> TensorDict:
        n_demo, n_online = self.split()
        parts = ([self.demos.sample(n_demo)] if n_demo else []) + ([self.online.sample(n_online)] if n_online else [])
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def extend(self, rows: TensorDict) -> None:
        self.online.extend(rows)


def demo_transitions(path, policy: HGARPolicy, actor: CandidateActor, task: str | None, reward: str,
                     max_episode_steps: int | None = None, episodes: int | None = None) -> tuple[TensorDict, dict]:
    """The demonstrations of the dataset at ``path`` as replay rows: each episode replayed through the
    chunk env from its recorded seed, the actions its env executed (a DART episode's recorded ones with
    their noise drawn again, ``executed_actions``) cut into chunks of Ta (the last padded with its final
    action, which the episode's end leaves unexecuted); the base's candidates sampled at every state.
    Raises DatasetError for a dataset of another task or an episode that does not replay as recorded."""
    from finetune.chunk_env import ChunkEnv
    from hgar_env.data.collect import episode_action_noise, executed_actions

    demos = dataset.load(path, keys=["action"])
    if "episode_seeds" not in demos.meta:
        raise dataset.DatasetError(f"{path} records no episode seeds (meta/episode_seeds): its episodes cannot be replayed")
    env = ChunkEnv(policy, task, reward, max_episode_steps)
    recorded = demos.attrs.get("env_id")
    if recorded is not None and recorded != env.env.spec.id:
        raise dataset.DatasetError(f"{path} holds {recorded} demonstrations; this policy fine-tunes on {env.env.spec.id}")
    Ta, obs_rows, chunks, rewards, terms, truncs = policy.cfg.n_action_steps, [], [], [], [], []
    n = demos.n_episodes if episodes is None else min(episodes, demos.n_episodes)
    noise = episode_action_noise(demos.attrs, demos.meta)
    for i in range(n):
        seed = int(demos.meta["episode_seeds"][i])
        actions = executed_actions(demos.episode(i)["action"].astype(np.float32), env.env.action_space, noise[i], seed)
        obs, _ = env.reset(seed=seed)
        executed, pad = 0, (-len(actions)) % Ta
        padded = np.concatenate([actions, np.repeat(actions[-1:], pad, 0)])
        for k in range(0, len(padded), Ta):
            chunk = padded[k : k + Ta]
            after, r, term, trunc, info = env.step(chunk)
            obs_rows.append(obs)
            chunks.append(chunk)
            rewards.append(r)
            terms.append(term)
            truncs.append(trunc or (k + Ta >= len(padded) and not term))  # a recording that ends unfinished: bootstrapped there
            executed += int(info["executed_steps"])
            obs = after
            if term or trunc:
                break
        if executed != len(actions):
            raise dataset.DatasetError(f"{path}: episode {i} (seed {seed}{', DART noise ' + str(noise[i]) if noise[i] else ''}) "
                                       f"ends after {executed} of its {len(actions)} recorded actions when replayed: the "
                                       "dataset does not replay in this env (another task, frame or version)")
        obs_rows.append(after)  # the state after the episode's last chunk
    env.close()
    return _demo_rows(obs_rows, chunks, rewards, terms, truncs, policy, actor), {"episodes": n, "chunks": len(chunks)}


def _demo_rows(obs_rows, chunks, rewards, terms, truncs, policy, actor, batch: int = 512) -> TensorDict:
    """Replay rows from the replayed episodes' observations (each episode's states, then the state after
    its last chunk) and chunks: features and candidates of every state in batches through ``actor``."""
    keys = obs_rows[0].keys()
    stacked = TensorDict({k: torch.as_tensor(np.stack([o[k] for o in obs_rows])) for k in keys}, [len(obs_rows)])
    parts = [actor.sample(stacked[i : i + batch]) for i in range(0, len(stacked), batch)]
    feats, cands = (torch.cat([p[k] for p in parts]) for k in ("features", "candidates"))
    # row j of the replay is state j; its next state is j + 1 within the episode (an episode's states
    # are followed by the state after its last chunk, which is no row's own state)
    own, nxt, j = [], [], 0
    for done in (t or u for t, u in zip(terms, truncs)):
        own.append(j)
        nxt.append(j + 1)
        j += 2 if done else 1
    own, nxt = torch.as_tensor(own), torch.as_tensor(nxt)
    normalised = policy.normalizer.normalize("action", torch.as_tensor(np.stack(chunks)))
    # a demonstration's "base" is the refiner's first sample at its state: what the residual learns to correct
    rows = {"features": feats[own], "base": cands[own, 0], "chunk": normalised.flatten(1).float(),
            "reward": torch.as_tensor(rewards, dtype=torch.float32), "terminated": torch.as_tensor(terms, dtype=torch.bool),
            "next_features": feats[nxt], "next_candidates": cands[nxt]}
    if actor.distill:  # the refiner's own samples at the demonstrations' states, which distillation re-ranks
        rows["horizons"] = torch.cat([p["horizons"] for p in parts])[own]
        rows["refiner_cond"] = torch.cat([p["refiner_cond"] for p in parts])[own].to(COND_DTYPE)
    return TensorDict(rows, [len(own)])


def exported(policy: HGARPolicy, critic: ChunkCritic, residual: ChunkResidual | None, samples: int,
             extra: dict | None = None, spread: float = 0.0) -> HGARPolicy:
    """The pretrained policy with (copies of) the residual and, for ``samples`` > 1, the critic picking
    among candidates moved apart by ``spread``."""
    cfg = policy.cfg.replace(select_samples=samples, select_spread=spread if samples > 1 else 0.0,
                             critic_members=critic.members if samples > 1 else 0,
                             critic_width=critic.layers[0].weight.shape[-1],
                             residual_scale=residual.scale if residual is not None else 0.0,
                             residual_width=residual.net[0].out_features if residual is not None else policy.cfg.residual_width,
                             extra={**policy.cfg.extra, **(extra or {})})
    with torch.random.fork_rng(devices=[]):  # its fresh weights, overwritten below, leave the run's RNG alone
        out = HGARPolicy(cfg, policy.normalizer)
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith(("critic.", "residual."))}
    for name, part in (("critic", critic if samples > 1 else None), ("residual", residual)):
        if part is not None:
            state.update({f"{name}.{k}": v.clone() for k, v in part.state_dict().items()})
    out.load_state_dict(state)
    return out.eval()
