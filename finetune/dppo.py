"""DPPO for H-GAR's refiner: the fine-action denoising chain as a sequence of Gaussian policy steps.

Inside one MDP step (one executed chunk) the fine head denoises x_T -> ... -> x_0 in ``S`` respaced
steps with a stochastic sampler (DDIM with eta > 0, each step's std floored at ``min_std``, noise clipped
at ``noise_clip`` sigma). The last ``K`` steps are the "actions" PPO optimises: each has an exact Gaussian
log-likelihood ``log N(x_{k-1}; mean_theta(x_k), std_k)``, averaged over the executed actions' elements
and clamped. The S - K earlier steps come from a frozen copy of the pretrained refiner; with
``explore_frozen`` off they keep the sampler's own std (none at eta = 0), so that exploration noise
enters only where the policy gradient is taken.

Frozen: backbone, goal head, coarse head, GOS, chunk encoder (so the bank is part of the env's state).
Trainable: IAAR and the fine head (``trainable`` chooses). In rollouts the actor stores the conditioning
computed by the frozen parts (``cond_coarse`` (B, H, D), ``cond_context`` (B, M, N, D)) and the chain, so
PPO epochs rerun only the trainable parts.

With ``autocast`` (bf16), the networks run under autocast and everything Gaussian (step means, stds,
log-likelihoods, the stored chain and conditioning) in float32; the trainer then recomputes each
iteration's old log-probabilities on the update path, so that a ratio starts at exactly 1.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from hgar_env.errors import UserError
from hgar_policy.diffusion import log_prob_elements
from hgar_policy.memory import MemoryBank
from hgar_policy.model import refiner_eps_fn, step_floors
from hgar_policy.policy import HGARPolicy
from hgar_policy.precision import autocast

TRAINABLE = ("iaar", "fine_head")
# per element, the log-density is clamped at LOGP_SPAN nats below the Gaussian's peak. DPPO clamps it to
# [-5, 2], which at its std floor of 0.1 (peak 1.38) is about the same span and never binds above; a fixed
# upper clamp at a smaller floor would flatten the density around the mean (at std 0.05 for |z| < 0.39,
# 30 % of the samples, at 0.02 for 84 %) and take those samples' gradient away.
LOGP_SPAN = 7.0


class ChainActor(nn.Module):
    """The policy's fine-action denoising chain as a stochastic actor for PPO (the module docstring):
    ``forward`` samples chunks in rollouts, ``chain_log_prob`` scores a stored chain under the current
    weights, ``export`` gives the fine-tuned ``HGARPolicy``."""

    def __init__(self, policy: HGARPolicy, ft_steps: int | None = None, eta: float = 1.0, min_std: float = 0.1,
                 noise_clip: float = 3.0, trainable: tuple[str, ...] = TRAINABLE, autocast: torch.dtype | None = None,
                 explore_frozen: bool = True):
        super().__init__()
        self.explore_frozen = explore_frozen
        self.autocast = autocast
        cfg = policy.cfg
        if not cfg.use_iaar:
            raise UserError("this checkpoint has no refiner (use_iaar is off): there is nothing to fine-tune")
        unknown = set(trainable) - set(TRAINABLE)
        if unknown or not trainable:
            raise UserError(f"trainable must be a non-empty subset of {TRAINABLE}, got {trainable}")
        self.policy, self.cfg = policy, cfg
        self.n_steps = cfg.sample_steps
        self.ft_steps = self.n_steps if ft_steps is None else ft_steps
        if not 1 <= self.ft_steps <= self.n_steps:
            raise UserError(f"ft_steps must lie in [1, {self.n_steps}] (the sampling steps), got {self.ft_steps}")
        self.eta, self.min_std, self.noise_clip = eta, min_std, noise_clip
        for p in policy.parameters():
            p.requires_grad_(False)
        for name in trainable:
            for p in getattr(policy.net, name).parameters():
                p.requires_grad_(True)
        # the pretrained refiner, for the S - K early denoising steps (a checkpoint fine-tuned so already
        # carries it: resuming, or fine-tuning it again, keeps the pretrained one)
        frozen = cfg.frozen_refiner_steps
        if frozen and frozen != self.n_steps - self.ft_steps:
            raise UserError(f"this checkpoint was fine-tuned on its last {self.n_steps - frozen} denoising steps; "
                            f"ft_steps must stay {self.n_steps - frozen}, got {self.ft_steps}")
        net = policy.net
        self.base_iaar = copy.deepcopy(net.base_iaar if frozen else net.iaar).requires_grad_(False)
        self.base_head = copy.deepcopy(net.base_fine_head if frozen else net.fine_head).requires_grad_(False)
        self.steps = policy.net.action_schedule.timesteps(self.n_steps)
        self.pairs = list(zip(self.steps, self.steps[1:] + [-1]))

    def _amp(self, device: torch.device):
        """The networks' autocast context (a no-op without ``autocast``)."""
        return autocast(self.autocast, device)

    # -- the frozen conditioning ------------------------------------------------------------------------
    @torch.no_grad()
    def condition(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation history -> (A_c (B, H, D), IAAR's context Z_inter (B, F-1, N, D) or Z), float32."""
        device = (td["observation"] if self.cfg.obs_mode == "lowdim" else td["pixels"]).device
        with self._amp(device):
            a_coarse, context = self._condition(td)
        return a_coarse.float(), context.float()

    def _condition(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        pol = self.policy
        if self.cfg.obs_mode == "lowdim":
            tokens, agent = pol.observation_inputs(td["observation"])  # (B, To, 1, d)
        else:
            tokens, agent = pol.observation_inputs(td["pixels"], td["agent_pos"])  # (B, To, N, Dt), (B, To, Dp)
        text = pol.instruction_inputs(tokens.shape[0], tokens.device)
        z, a_coarse = pol.net.encode(tokens, text, agent)
        z_inter = pol.net.gos(pol.net.goal_source(z), a_coarse) if pol.net.gos is not None else None
        return a_coarse, (z_inter if z_inter is not None else z)

    def _bank(self, td) -> MemoryBank | None:
        if not self.cfg.use_bank:
            return None
        return MemoryBank.from_state(td["bank_entries"], td["bank_count"], self.cfg.bank_strategy)

    def _gaussian(self, head, a_fine, x, t, t_prev, floor: bool = True):
        """(mean, std) of one reverse step from x_t, std floored (with ``floor``)."""
        tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
        with self._amp(x.device):
            eps = head(x, tt, a_fine)
        mean, std = self.policy.net.action_schedule.step(eps.float(), x, t, t_prev, self.eta)
        return mean, (std.clamp(min=self.min_std) if floor else std)

    # -- rollouts ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sample one chunk per row of ``tensordict`` (a single env's unbatched one too); writes
        ``action`` (Ta, Da), ``chain``, ``sample_log_prob`` and the cached conditioning."""
        if tensordict.batch_dims == 0:
            return self.forward(tensordict.unsqueeze(0)).squeeze(0)
        td = tensordict
        cfg, net = self.cfg, self.policy.net
        a_coarse, context = self.condition(td)
        bank = self._bank(td)
        with self._amp(a_coarse.device):
            fine = net.iaar(a_coarse, context, bank)
            base = self.base_iaar(a_coarse, context, bank) if self.ft_steps < self.n_steps else None
        n, k = self.n_steps, self.ft_steps  # the first n - k steps run the frozen copy of the refiner
        eps = refiner_eps_fn(net.fine_head, fine, self.base_head, base, self.steps[: n - k])

        def eps_fn(x, t):  # the network under autocast, the Gaussian algebra in float32
            with self._amp(x.device):
                return eps(x, t).float()

        floors = step_floors(n, self.min_std, None if self.explore_frozen else k)
        x, chain, gaussians = net.action_schedule.sample(
            eps_fn, (a_coarse.shape[0], cfg.horizon, cfg.action_dim), n, self.eta, device=a_coarse.device,
            min_std=floors, noise_clip=self.noise_clip, return_chain=True)
        logps = [self._logp(chain[:, i + 1], *gaussians[i]) for i in range(n - k, n)]
        td["cond_coarse"], td["cond_context"] = a_coarse, context
        td["chain"] = chain  # (B, S + 1, H, Da)
        td["sample_log_prob"] = torch.stack(logps, dim=1)  # (B, K)
        action = self.policy.normalizer.unnormalize("action", x.clamp(-1, 1))[:, : cfg.n_action_steps]
        td["action"] = action  # (B, Ta, Da), absolute
        return td

    def _logp(self, x, mean, std) -> torch.Tensor:
        """Per-element log-density over the executed actions, clamped below, averaged: (B,)."""
        Ta = self.cfg.n_action_steps
        std = std[:, :Ta]
        lp = log_prob_elements(x[:, :Ta], mean[:, :Ta], std)
        peak = -std.log() - 0.5 * math.log(2 * math.pi)
        return torch.maximum(lp, peak - LOGP_SPAN).flatten(1).mean(1)

    # -- PPO updates ------------------------------------------------------------------------------------
    def chain_log_prob(self, td: TensorDictBase) -> torch.Tensor:
        """Log-probabilities (B, K) of the stored chain's fine-tuned steps under the current weights,
        from the cached conditioning (no backbone)."""
        net = self.policy.net
        with self._amp(td["chain"].device):
            fine = net.iaar(td["cond_coarse"], td["cond_context"], self._bank(td))
        chain = td["chain"]
        out = []
        for k in range(self.n_steps - self.ft_steps, self.n_steps):
            t, t_prev = self.pairs[k]
            mean, std = self._gaussian(net.fine_head, fine, chain[:, k], t, t_prev)
            out.append(self._logp(chain[:, k + 1], mean, std))
        return torch.stack(out, dim=1)

    def export(self, sampler: dict, extra: dict | None = None) -> HGARPolicy:
        """A complete policy with the fine-tuned weights that samples as ``sampler`` (config fields) says,
        with the frozen refiner for the first S - K steps as in training (``frozen_refiner_steps``)."""
        cfg = self.cfg.replace(**sampler, frozen_refiner_steps=self.n_steps - self.ft_steps, extra={**self.cfg.extra, **(extra or {})})
        with torch.random.fork_rng(devices=[]):  # its initial weights, overwritten below, leave the run's RNG alone
            out = HGARPolicy(cfg, self.policy.normalizer)
        state = {k: v for k, v in self.policy.state_dict().items() if not k.startswith(("net.base_iaar.", "net.base_fine_head."))}
        if self.ft_steps < self.n_steps:
            state.update({f"net.base_iaar.{k}": v for k, v in self.base_iaar.state_dict().items()})
            state.update({f"net.base_fine_head.{k}": v for k, v in self.base_head.state_dict().items()})
        out.load_state_dict(state)
        return out.eval()

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.policy.parameters() if p.requires_grad]

    def sampler_config(self) -> dict:
        """The config fields that make ``HGARPolicy`` sample the chain this actor trains."""
        return {"sample_eta": self.eta, "sample_min_std": self.min_std, "sample_noise_clip": self.noise_clip,
                "sample_floor_steps": None if self.explore_frozen else self.ft_steps}


class Critic(nn.Module):
    """V(s) on the chunk env's ``critic_state``: the privileged state where the task gives one; else the frozen
    backbone's pooled latents of the observation (detached) beside the state, which then holds the time
    left alone (``latents``). ``in_keys`` are what it reads.

    The state ends with the share of the time limit left; V is scaled by it, so a state at the limit is
    worth 0 and the bootstrap at a time-limit end is anchored."""

    def __init__(self, actor: ChainActor, state_dim: int, width: int = 256, latents: bool = False):
        super().__init__()
        self._actor = [actor]  # a list, not a submodule: the actor's weights are not the critic's
        self.latents = latents
        obs_keys = ["observation"] if actor.cfg.obs_mode == "lowdim" else ["pixels", "agent_pos"]
        self.in_keys = (obs_keys if latents else []) + ["critic_state"]
        dim = state_dim + (actor.cfg.width if latents else 0)
        self.net = nn.Sequential(nn.Linear(dim, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(), nn.Linear(width, 1))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        state = inputs[-1].float()
        x = state
        if self.latents:
            obs = inputs[:-1]
            # GAE may pass (B, T, ...) before each env's (To, C, H, W, 3) pixels or (To, d) observations
            lead = obs[0].shape[: -5 if self.in_keys[0] == "pixels" else -2]
            flat = TensorDict({k: v.reshape(-1, *v.shape[len(lead):]) for k, v in zip(self.in_keys, obs)}, [])
            _, context = self._actor[0].condition(flat)
            x = torch.cat([context.flatten(1, 2).mean(1).reshape(*lead, -1).float(), state], dim=-1)
        return self.net(x) * state[..., -1:]  # (..., 1), 0 with no time left

    def module(self):
        """As a torchrl ``TensorDictModule`` writing ``state_value``, for GAE."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(self, in_keys=list(self.in_keys), out_keys=["state_value"])


class DPPOLoss(LossModule):
    """PPO's clipped surrogate applied to each fine-tuned denoising step with the chunk's advantage, and
    the critic's squared error. Reads ``advantage`` and ``value_target`` (from torchrl's GAE)."""

    def __init__(self, actor: ChainActor, critic: Critic, clip_epsilon: float = 0.01, normalize_advantage: bool = True):
        """The critic's loss is its plain squared error: actor and critic have their own optimisers (and
        learning rates), so a weight on it would only rescale the critic's gradient before AdamW. Every
        fine-tuned denoising step clips its ratio at ``clip_epsilon`` and weighs alike (DPPO's per-step
        clip schedule and denoising discount were measured to change nothing here: docs/results.md)."""
        super().__init__()
        self.actor, self.critic = actor, critic
        self.normalize_advantage = normalize_advantage
        self.clip_epsilon = clip_epsilon

    def forward(self, td: TensorDictBase) -> TensorDict:
        adv = td["advantage"].reshape(-1, 1)  # (B, 1): one per chunk, shared by its denoising steps
        if self.normalize_advantage and adv.numel() > 1:
            adv = (adv - adv.mean()) / adv.std().clamp(min=1e-8)
        new = self.actor.chain_log_prob(td)  # (B, K)
        log_ratio = new - td["sample_log_prob"]
        ratio = log_ratio.exp()
        clip = self.clip_epsilon
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)  # (B, K)
        value = self.critic(*(td[k] for k in self.critic.in_keys))
        loss_critic = ((value - td["value_target"]) ** 2).mean()
        with torch.no_grad():
            kl = ((ratio - 1) - log_ratio).mean()
            clip_fraction = ((ratio - 1).abs() > clip).float().mean()
            target = td["value_target"]  # explained variance: 1 is a perfect critic, 0 a constant one
            explained = 1 - (target - value).var() / target.var().clamp(min=1e-8)
        return TensorDict({"loss_objective": -surrogate.mean(), "loss_critic": loss_critic,
                           "kl_approx": kl, "clip_fraction": clip_fraction, "value_mse": loss_critic.detach(),
                           "value_explained_variance": explained}, [])
