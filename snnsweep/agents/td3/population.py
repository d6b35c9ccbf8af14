"""A population of TD3 members trained in lockstep (`TD3Population`) and `train_population`.

The networks and the per-transition arithmetic are in `algorithm.py`; here is what runs them: one
environment step for every member (exploration, replay write), one critic update per step and an
actor and target update every `policy_delay`, evaluation, and each member's result.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.func import functional_call

from snnsweep.agents import compiling, hardware
from snnsweep.agents.common import MemberResult, member_state, paper_metrics, state_dict_bytes
from snnsweep.agents.matmul_copies import MatmulCopies
from snnsweep.agents.memory import check_replay_memory  # /proc/meminfo: plumbing beside the algorithm
from snnsweep.agents.raster import encode as raster_npz  # the raster.npz format lives in agents/raster.py
from snnsweep.agents.replay import PopulationReplay
from snnsweep.agents.settings import TD3Settings
from snnsweep.agents.snapshot_file import SnapshotError
from snnsweep.agents.td3 import snapshot as td3_snapshot
from snnsweep.agents.td3.algorithm import (
    AUTO_COMPILE_MEMBER_STEPS,
    MATMUL_DTYPES,
    STREAM_EXPLORE,
    STREAM_REPLAY,
    STREAM_SMOOTH,
    PopulationActor,
    TD3Member,
    default_membrane,
    resolved,
    smoothed_target_actions,
    stream_seed,
    td3_targets,
    twin_critics,
)
from snnsweep.agents.td3.native import native_actor
from snnsweep.envs.gym_population import GymPopulation, ObsNormaliser
from snnsweep.errors import UserError
from snnsweep.files import remove_partial_writes


class TD3Population:
    """P TD3 members trained in lockstep: one env step and (after warm-up) one critic update each per call."""

    def __init__(self, settings: TD3Settings, members: Sequence[TD3Member], device: torch.device | str | None = None):
        if not members:
            raise UserError("a population needs at least one member")
        self.members = list(members)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        settings = resolved(settings, self.device.type)  # "auto" chosen once: extra and the snapshots record it
        slow = hardware.slow_matmul_dtype_notice(settings.matmul_dtype, self.device.type)
        if slow:
            compiling.notice(slow)  # printed once per process, and sent on to the driver from a worker
        self.settings = s = settings
        self.membranes = [m.membrane if m.membrane is not None else default_membrane(s.env, m.variant) for m in members]
        seeds = [m.seed for m in members]
        self.env = GymPopulation(s.env, seeds)
        P, obs_dim, act_dim = len(members), self.env.obs_dim, self.env.act_dim
        self.num_members, self.obs_dim, self.act_dim = P, obs_dim, act_dim
        self.max_action = self.env.max_action
        try:
            capacity = check_replay_memory(s, P, obs_dim, act_dim)
        except UserError:
            self.env.close()
            raise
        dev = self.device
        self.actor = PopulationActor(members, self.membranes, obs_dim, act_dim, self.max_action, s, dev.type).to(dev)
        self.actor_target = copy.deepcopy(self.actor)
        self.critics = twin_critics(members, obs_dim, act_dim, s, dev.type).to(dev)
        self.critics_target = copy.deepcopy(self.critics)
        for p in (*self.actor_target.parameters(), *self.critics_target.parameters()):
            p.requires_grad_(False)
        # bf16 matmuls: each weight matrix cast once per update instead of once per forward
        dtype = MATMUL_DTYPES[s.matmul_dtype]
        self.actor_w = MatmulCopies(self.actor, dtype, trainable=True)
        self.actor_target_w = MatmulCopies(self.actor_target, dtype, trainable=False)
        self.critics_w = MatmulCopies(self.critics, dtype, trainable=True)
        self.critics_target_w = MatmulCopies(self.critics_target, dtype, trainable=False)
        # fused Adam: one kernel per parameter instead of a dozen elementwise passes (same arithmetic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=s.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=s.critic_lr, fused=True)
        compile_, notice = compiling.decide(s.compile, P * s.steps >= AUTO_COMPILE_MEMBER_STEPS, dev)
        if notice:
            compiling.notice(notice)
        # the spiking actors in native code where it runs (the critics and any ANN actors stay in torch)
        self.native = native_actor(self.actor, self.actor_target, s, dev)
        # the two losses hold nearly all of a step's arithmetic; compiled, inductor fuses the actor's LIF
        # chain (torch path) or the critics' products, biases and ReLUs (native actor: the kernel computes
        # the actions outside the compiled part)
        native = self.native is not None
        self._critic_loss = compiling.CompiledOrEager(self.critic_loss_given if native else self.critic_loss_with, compile_)
        self._actor_loss = compiling.CompiledOrEager(self.actor_q_loss if native else self.actor_loss_with, compile_)
        self.replay = PopulationReplay([stream_seed(x, STREAM_REPLAY) for x in seeds], capacity, obs_dim, act_dim, device=dev)
        self.normaliser = ObsNormaliser(P, self.env.obs_high, device=dev)
        self.explore_rngs = [np.random.default_rng(stream_seed(x, STREAM_EXPLORE)) for x in seeds]
        self.smooth_gens = [torch.Generator().manual_seed(stream_seed(x, STREAM_SMOOTH)) for x in seeds]
        self.active = np.ones(P, dtype=bool)
        self.errors: list[str | None] = [None] * P
        self.episode_returns: list[list[float]] = [[] for _ in range(P)]
        self.eval_curve: list[list[list[float]]] = [[] for _ in range(P)]
        self.critic_updates = 0
        self.env_steps = 0
        self.eval_env_steps = 0  # environment steps of every evaluation so far, all members together
        self.last_critic_loss = torch.full((P,), float("nan"))
        self.last_actor_loss = torch.full((P,), float("nan"))
        obs = torch.as_tensor(self.env.reset(), device=dev)
        self.normaliser.update(obs)
        self._eval_envs: list[list] | None = None

    # -- acting ---------------------------------------------------------------------------

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Exploration actions [P, act_dim]: uniform during warm-up, then mu(s) + N(0, (0.1 max_action)^2) per dim."""
        s, A, hi = self.settings, self.act_dim, self.max_action
        if self.env_steps < s.warmup_steps:
            return np.stack([rng.uniform(-hi, hi, A) for rng in self.explore_rngs]).astype(np.float32)
        with torch.no_grad():
            x = torch.as_tensor(obs, device=self.device).unsqueeze(1)
            mu = self.policy(x).squeeze(1).cpu().numpy()
        noise = np.stack([rng.normal(0.0, s.exploration_noise * hi, A) for rng in self.explore_rngs])
        return np.clip(mu + noise, -hi, hi).astype(np.float32)

    def step(self) -> None:
        """One environment step for every active member, stored in its replay; then one update after warm-up."""
        rows = np.flatnonzero(self.active)
        if rows.size == 0:
            return
        obs = self.env.obs.copy()
        actions = self.act(obs)
        bad = ~np.isfinite(actions).all(axis=1)
        for m in rows[bad[rows]]:
            self.fail(int(m), f"actor produced a non-finite action at env step {self.env_steps}")
        rows = np.flatnonzero(self.active)
        if rows.size == 0:
            return
        out = self.env.step(actions[rows], members=rows)
        dev = self.device
        t = lambda a: torch.as_tensor(a, device=dev)  # noqa: E731
        # raw observations in the buffer; the TRUE next observation, and terminated only (not truncated)
        self.replay.add(t(obs[rows]), t(actions[rows]), t(out.reward), t(out.next_obs), t(out.terminated.astype(np.float32)), members=rows)
        r = t(rows)
        self.normaliser.update(t(out.next_obs), r)
        self.normaliser.update(t(out.obs), r)
        for m, ret, _ in out.finished_returns:
            self.episode_returns[m].append(ret)
        self.env_steps += 1
        if self.env_steps > self.settings.warmup_steps:
            self.learn()

    def policy(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        """mu(s) [P, B, act_dim] float32 of the online (or target) actors, without gradient."""
        actor, weights = (self.actor_target, self.actor_target_w) if target else (self.actor, self.actor_w)
        with torch.no_grad():
            if self.native is not None:
                return actor(obs, self.normaliser.max_abs, snn_readout=lambda x: self.native.forward(x, target)[0])[0]
            return functional_call(actor, weights.tensors, (obs, self.normaliser.max_abs))[0].float()

    @property
    def backends(self) -> dict[str, str]:
        """Which code computes each part of a step (recorded in every member's result)."""
        actor = "native" if self.native is not None else "torch"
        losses = "compiled" if self.compiled else "eager"
        return {"actor": actor if self.actor.snn is not None else "torch", "critics": f"torch-{losses}"}

    @property
    def compiled(self) -> bool:
        return self._critic_loss.active

    @property
    def compile_s(self) -> float | None:
        return compiling.compile_seconds(self._critic_loss, self._actor_loss)

    def fail(self, member: int, reason: str) -> None:
        if self.active[member]:
            self.active[member] = False
            self.errors[member] = reason

    # -- learning -------------------------------------------------------------------------

    def smoothing_noise(self) -> torch.Tensor:
        """[P, B, act_dim] standard normal, each member's rows from its own stream."""
        B, A = self.settings.batch_size, self.act_dim
        return torch.stack([torch.randn(B, A, generator=g) for g in self.smooth_gens]).to(self.device)

    def critic_loss(self, batch: dict[str, torch.Tensor], noise: torch.Tensor) -> torch.Tensor:
        """Per-member critic loss [P]: MSE(Q1, y) + MSE(Q2, y) with the smoothed, twin-min target."""
        if self.native is not None:
            a_next = self.policy(batch["next_obs"], target=True)
            return self._critic_loss(batch, a_next, noise, self.critics_w.tensors, self.critics_target_w.tensors)
        return self._critic_loss(batch, noise, self.critics_w.tensors, self.critics_target_w.tensors,
                                 self.actor_target_w.tensors)

    def critic_loss_with(
        self, batch: dict[str, torch.Tensor], noise: torch.Tensor, critics_w: dict[str, torch.Tensor],
        critics_target_w: dict[str, torch.Tensor], actor_target_w: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """`critic_loss` with the networks' bf16 weight copies passed in (`MatmulCopies.tensors`; empty in
        float32), so that the compiled function takes them as inputs."""
        with torch.no_grad():
            a_next = functional_call(self.actor_target, actor_target_w, (batch["next_obs"], self.normaliser.max_abs))[0]
        return self.critic_loss_given(batch, a_next.float(), noise, critics_w, critics_target_w)

    def critic_loss_given(
        self, batch: dict[str, torch.Tensor], a_next: torch.Tensor, noise: torch.Tensor,
        critics_w: dict[str, torch.Tensor], critics_target_w: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """`critic_loss_with` from the target actors' actions a_next = mu'(s') [P, B, act_dim] (before smoothing)."""
        s, P = self.settings, self.num_members
        obs, act = batch["obs"], batch["action"]
        with torch.no_grad():
            nxt = batch["next_obs"]
            a_next = smoothed_target_actions(a_next, noise, s, self.max_action)
            x_next = torch.cat([nxt, a_next], dim=-1)
            q_next = functional_call(self.critics_target, critics_target_w, (torch.cat([x_next, x_next]),)).squeeze(-1)
            y = td3_targets(batch["reward"], batch["terminated"], q_next[:P], q_next[P:], s.gamma)
        x = torch.cat([obs, act], dim=-1)
        q = functional_call(self.critics, critics_w, (torch.cat([x, x]),)).squeeze(-1)
        return ((q[:P] - y) ** 2).mean(dim=1) + ((q[P:] - y) ** 2).mean(dim=1)

    def actor_loss(self, obs: torch.Tensor) -> torch.Tensor:
        """Per-member actor loss [P]: -mean Q1(s, mu(s)). The critics' weights enter as constants: the
        actor step needs no gradient for them (a compiled backward would otherwise compute it)."""
        fixed = {**{n: p.detach() for n, p in self.critics.named_parameters()}, **self.critics_w.detached()}
        # with the native actor, the compiled loss is `actor_q_loss`; this one then runs the torch actor
        loss = self._actor_loss if self.native is None else self.actor_loss_with
        return loss(obs, self.actor_w.tensors, fixed)

    def actor_loss_with(self, obs: torch.Tensor, actor_w: dict[str, torch.Tensor],
                        critics_fixed: dict[str, torch.Tensor]) -> torch.Tensor:
        """`actor_loss` with the actor's weight copies and the critics' constant weights passed in."""
        a = functional_call(self.actor, actor_w, (obs, self.normaliser.max_abs))[0].float()
        return self.actor_q_loss(obs, a, critics_fixed)

    def actor_q_loss(self, obs: torch.Tensor, a: torch.Tensor, critics_fixed: dict[str, torch.Tensor]) -> torch.Tensor:
        """-mean Q1(s, a) per member [P] for the actions a [P, B, act_dim]."""
        return -functional_call(self.critics, critics_fixed, (torch.cat([obs, a], dim=-1),)).mean(dim=(1, 2))

    def native_actor_step(self, obs: torch.Tensor, rows: torch.Tensor,
                          critics_fixed: dict[str, torch.Tensor]) -> torch.Tensor:
        """The actor loss [P] and its gradients in the actors' .grad, with the spiking actors in native code:
        the kernel's readout membranes enter autograd as a leaf, whose gradient (through the critic and the
        tanh) the kernel's backward turns into the spiking weights' gradients."""
        kept: dict[str, torch.Tensor] = {}

        def readout(x: torch.Tensor) -> torch.Tensor:
            kept["x"], kept["mem"] = x, self.native.forward(x)[0].requires_grad_()
            return kept["mem"]

        a = self.actor(obs, self.normaliser.max_abs, snn_readout=readout)[0]
        losses = self._actor_loss(obs, a, critics_fixed)
        losses[rows].sum().backward()
        g_mem = kept["mem"].grad if kept["mem"].grad is not None else torch.zeros_like(kept["mem"])
        for w, g in zip(self.actor.snn.weights, self.native.backward(kept["x"], g_mem)):
            w.grad = g
        return losses

    def learn(self) -> None:
        """One critic update for every member; every `policy_delay` updates also the actor and the targets."""
        s = self.settings
        batch = self.replay.sample(s.batch_size)
        rows = torch.as_tensor(np.flatnonzero(self.active), device=self.device)
        losses = self.critic_loss(batch, self.smoothing_noise())
        self.critic_opt.zero_grad(set_to_none=True)
        losses[rows].sum().backward()  # failed members get no gradient; the sum keeps members independent
        self.critics_w.grads_to_masters()
        self.critic_opt.step()
        self.critics_w.refresh()
        self.last_critic_loss = losses.detach().cpu()
        self.critic_updates += 1
        self._check_finite(self.last_critic_loss, "critic loss")
        if self.critic_updates % s.policy_delay == 0:
            self.actor_opt.zero_grad(set_to_none=True)
            rows = torch.as_tensor(np.flatnonzero(self.active), device=self.device)
            if self.native is not None:
                fixed = {**{n: p.detach() for n, p in self.critics.named_parameters()}, **self.critics_w.detached()}
                a_losses = self.native_actor_step(batch["obs"], rows, fixed)
            else:
                a_losses = self.actor_loss(batch["obs"])
                a_losses[rows].sum().backward()
            self.actor_w.grads_to_masters()
            self.actor_opt.step()
            self.actor_w.refresh()
            self.last_actor_loss = a_losses.detach().cpu()
            self._check_finite(self.last_actor_loss, "actor loss")
            self.update_targets()

    def update_targets(self) -> None:
        tau = self.settings.tau
        with torch.no_grad():
            for online, target in ((self.actor, self.actor_target), (self.critics, self.critics_target)):
                torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)
        self.actor_target_w.refresh()
        self.critics_target_w.refresh()

    def _check_finite(self, losses: torch.Tensor, what: str) -> None:
        for m in np.flatnonzero(self.active & ~np.isfinite(losses.numpy())):
            self.fail(int(m), f"{what} became non-finite at env step {self.env_steps} (critic update {self.critic_updates})")

    # -- evaluation -----------------------------------------------------------------------

    def _eval_env_grid(self, width: int) -> list[list]:
        """P x `width` evaluation environments, made on first need and reused (seeded per episode)."""
        import gymnasium as gym

        if self._eval_envs is None:
            self._eval_envs = [[] for _ in range(self.num_members)]
        for row in self._eval_envs:
            row.extend(gym.make(self.settings.env) for _ in range(width - len(row)))
        return self._eval_envs

    def evaluate(self, episodes: int, raster: bool = False) -> dict:
        """Deterministic policy (no noise), episode k reset with seed eval_seed + k for every member.

        Returns returns [P, episodes], firing rates [P, layers] of the spiking members (others
        NaN; spikes per neuron per simulation step over all evaluation steps) and, with
        raster=True, per spiking member the bool spike raster [steps, T-1, N] of each hidden
        layer in episode 0.
        """
        s, P = self.settings, self.num_members
        E = min(s.eval_parallel, episodes)
        envs = self._eval_env_grid(E)
        n_layers = len(s.hidden)
        returns = np.zeros((P, episodes))
        spike_sum = np.zeros((P, n_layers))
        neuron_steps = np.zeros(P)
        rasters: dict[int, list[list[np.ndarray]]] = {}
        snn_rows = self.actor.snn_rows
        obs_max = self.normaliser.max_abs
        for start in range(0, episodes, E):
            n = min(E, episodes - start)
            obs = np.zeros((P, n, self.obs_dim), dtype=np.float32)
            for p in range(P):
                for e in range(n):
                    obs[p, e] = envs[p][e].reset(seed=s.eval_seed + start + e)[0]
            alive = np.zeros((P, n), dtype=bool)
            alive[self.active] = True
            record_raster = raster and start == 0
            while alive.any():
                self.eval_env_steps += int(alive.sum())
                with torch.no_grad():
                    a, rec = self.actor(torch.as_tensor(obs, device=self.device), obs_max,
                                        record=("raster" if record_raster else "counts") if snn_rows else None)
                a = a.float().cpu().numpy()
                if rec is not None:
                    counts = torch.stack(rec.counts, dim=-1).cpu().numpy()  # [P_snn, n, layers]
                    for j, p in enumerate(snn_rows):
                        live = alive[p]
                        spike_sum[p] += counts[j][live].sum(axis=0)
                        neuron_steps[p] += live.sum()
                        if record_raster and live[0]:
                            rasters.setdefault(p, [[] for _ in range(n_layers)])
                            for li, r in enumerate(rec.raster):
                                rasters[p][li].append(r[:, j, 0].cpu().numpy().astype(bool))
                for p, e in zip(*np.nonzero(alive)):
                    o, r, term, trunc, _ = envs[p][e].step(a[p, e])
                    returns[p, start + e] += r
                    obs[p, e] = o
                    if term or trunc or not np.isfinite(r):
                        alive[p, e] = False
        widths = np.asarray(s.hidden, dtype=np.float64)
        rates = np.full((P, n_layers), np.nan)
        for p in snn_rows:
            if neuron_steps[p] > 0:
                rates[p] = spike_sum[p] / (neuron_steps[p] * widths * s.sim_time)
        out = {"returns": returns, "firing_rates": rates}
        if raster:
            out["rasters"] = {p: [np.stack(layer) for layer in layers] for p, layers in rasters.items()}
        return out

    def periodic_eval(self) -> None:
        ev = self.evaluate(self.settings.eval_episodes)
        for p in np.flatnonzero(self.active):
            self.eval_curve[p].append([self.env_steps, float(ev["returns"][p].mean())])

    # -- results --------------------------------------------------------------------------

    def actor_checkpoint(self, member: int) -> dict[str, torch.Tensor]:
        """Member's actor as a P = 1 state dict of its network, plus `obs_max` [1, obs_dim]."""
        if member in self.actor.ann_rows:
            state = member_state(self.actor.ann.state_dict(), self.actor.ann_rows.index(member))
        else:
            state = member_state(self.actor.snn.state_dict(), self.actor.snn_rows.index(member))
        state["obs_max"] = self.normaliser.max_abs[member : member + 1].clone()
        return state

    # -- snapshots (the format: snnsweep.agents.td3.snapshot) -----------------------------------

    def snapshot(self, path: Path, elapsed_s: float = 0.0) -> int:
        """Write everything the next step depends on to `path`, atomically; the file's size in bytes."""
        return td3_snapshot.save(self, path, elapsed_s)

    def restore(self, path: Path) -> float:
        """Continue from the snapshot at `path` (written by a population of the same settings and members);
        the wall time its run had spent. Raises SnapshotError, leaving this population unusable."""
        return td3_snapshot.load(self, path)

    def close(self) -> None:
        self.env.close()
        for row in self._eval_envs or []:
            for env in row:
                env.close()



def train_population(
    settings: TD3Settings,
    members: Sequence[TD3Member],
    progress: Callable[[int, int], None] | None = None,
    device: torch.device | str | None = None,
    on_eval: Callable[[int, list[float]], None] | None = None,
    snapshot_path: Path | str | None = None,
) -> list[MemberResult]:
    """Train every member for `settings.steps` env steps, evaluate, and return one MemberResult each.

    `on_eval(env_steps, returns)`, if given, is called after every periodic evaluation with each
    member's mean evaluation return (NaN for failed members); Optuna searches report and prune on it.

    With `snapshot_path`: a snapshot already there is continued from (one that cannot be used costs
    one notice line and training starts from zero), and every `settings.snapshot_every` env steps
    the population's whole state replaces it; the caller deletes it once the results are safe.
    extra["resumed_from_step"] says where a resumed run took over (None: from zero).

    metric = mean return of the final deterministic evaluation (final_eval_episodes episodes,
    fixed seeds); solved = metric >= the env's reward threshold (gymnasium's spec; none for
    Pendulum); episodes_to_solve and extra["train_metric"] come from the training returns
    (the paper's 100-episode moving average).
    """
    start = time.perf_counter()
    s = settings
    path = Path(snapshot_path) if snapshot_path is not None else None
    pop, earlier_s, not_used = _start_or_resume(settings, members, device, path)
    resumed_from = pop.env_steps if earlier_s is not None else None
    snapshot_noticed = False
    # where this run's wall time goes, per phase (extra["timings"]; since the last start, a resumed run's
    # since it resumed): what a projection to a longer budget scales. The first `policy_delay` updates since
    # the start compile both losses, forward and backward (or load them from the cache): they are counted
    # once, in first_updates_s, so that learn_s holds only steps that a longer budget repeats
    timings = {"setup_s": time.perf_counter() - start, "warmup_s": 0.0, "first_updates_s": 0.0, "learn_s": 0.0,
               "learn_steps": 0, "eval_s": 0.0, "eval_env_steps": 0, "final_eval_s": 0.0, "final_eval_env_steps": 0}
    eval_steps_before, updates_before = pop.eval_env_steps, pop.critic_updates
    try:
        for _ in range(pop.env_steps, s.steps):
            tick = time.perf_counter()
            pop.step()
            if pop.env_steps <= s.warmup_steps:
                phase = "warmup_s"
            elif pop.critic_updates - updates_before <= s.policy_delay:
                phase = "first_updates_s"
            else:
                phase = "learn_s"
                timings["learn_steps"] += 1
            timings[phase] += time.perf_counter() - tick
            if s.eval_every and pop.env_steps % s.eval_every == 0 and pop.env_steps < s.steps:
                tick = time.perf_counter()
                pop.periodic_eval()
                timings["eval_s"] += time.perf_counter() - tick
                if on_eval is not None:
                    on_eval(pop.env_steps, [c[-1][1] if pop.active[p] and c else float("nan") for p, c in enumerate(pop.eval_curve)])
            if progress is not None and (pop.env_steps % s.progress_every == 0 or pop.env_steps == s.steps):
                progress(pop.env_steps, s.steps)
            if path is not None and s.snapshot_every and pop.env_steps % s.snapshot_every == 0 and pop.env_steps < s.steps:
                snapshot_noticed = _write_snapshot(pop, path, (earlier_s or 0.0) + time.perf_counter() - start,
                                                   snapshot_noticed)
            if not pop.active.any():
                break
        tick, timings["eval_env_steps"] = time.perf_counter(), pop.eval_env_steps
        final = pop.evaluate(s.final_eval_episodes, raster=True)
        timings["final_eval_s"] = time.perf_counter() - tick
        timings["final_eval_env_steps"] = pop.eval_env_steps - timings["eval_env_steps"]
        timings["eval_env_steps"] -= eval_steps_before
        wall = (earlier_s or 0.0) + time.perf_counter() - start
        threshold = pop.env.envs[0].spec.reward_threshold if pop.env.envs[0].spec else None
        results = [_result(pop, p, final, reward_threshold=threshold, wall_time=wall, timings=timings)
                   for p in range(len(members))]
        for r in results:
            r.extra["resumed_from_step"] = resumed_from
            if not_used is not None:
                r.extra["snapshot_not_used"] = not_used
        return results
    finally:
        pop.close()


def _start_or_resume(
    settings: TD3Settings, members: Sequence[TD3Member], device: torch.device | str | None, path: Path | None,
) -> tuple[TD3Population, float | None, str | None]:
    """A population restored from the snapshot at `path`, with the wall time its run had spent, or a new one
    (None) where there is none; and why a snapshot there was not used (None: it was, or there was none)."""
    pop = TD3Population(settings, members, device)
    if path is None:
        return pop, None, None
    remove_partial_writes(path)  # a run killed while writing a snapshot leaves its temporary file
    if not path.exists():
        return pop, None, None
    try:
        return pop, pop.restore(path), None
    except SnapshotError as exc:
        compiling.notice(f"snapshot {path} not used ({exc}); training from step 0")
        pop.close()
        return TD3Population(settings, members, device), None, str(exc)


def _write_snapshot(pop: TD3Population, path: Path, elapsed_s: float, noticed: bool) -> bool:
    """Write the population's snapshot; one that cannot be written (a full disk) costs the training nothing
    but one notice line, the first time. Whether a notice has been printed."""
    try:
        pop.snapshot(path, elapsed_s)
    except OSError as exc:
        if not noticed:
            compiling.notice(f"cannot write the snapshot {path} ({exc.strerror or exc}); training on without it")
        return True
    return noticed


def _result(pop: TD3Population, p: int, final: dict, *, reward_threshold: float | None, wall_time: float,
            timings: dict[str, float]) -> MemberResult:
    """Member p's MemberResult after training; `final` is the final evaluation (`TD3Population.evaluate`, rasters on)."""
    s, m = pop.settings, pop.members[p]
    returns = pop.episode_returns[p]
    train_metric, _, to_solve = paper_metrics(returns, reward_threshold)
    if not pop.active[p]:
        return MemberResult(status="failed", error=pop.errors[p], episode_returns=returns,
                            wall_time_s=wall_time, env_steps=pop.env_steps)
    ev = final["returns"][p]
    mean = float(ev.mean())
    rates = final["firing_rates"][p]
    artifacts = {}
    if p in final["rasters"]:
        artifacts["raster.npz"] = raster_npz(final["rasters"][p], s.sim_time)
    membrane = pop.membranes[p]
    return MemberResult(
        status="completed",
        episode_returns=returns,
        metric=mean,
        solved=bool(reward_threshold is not None and mean >= reward_threshold),
        episodes_to_solve=to_solve,
        firing_rates=[] if m.variant == "ann" else [float(r) for r in rates],
        wall_time_s=wall_time,
        env_steps=pop.env_steps,
        extra={
            "variant": m.variant,
            "env": s.env,
            "membrane": None if membrane is None else [membrane.alpha, membrane.beta, membrane.threshold, membrane.sigma],
            "eval_curve": pop.eval_curve[p],
            "final_eval_mean": mean,
            "final_eval_std": float(ev.std()),
            "final_eval_returns": [float(r) for r in ev],
            "train_metric": train_metric,
            "critic_updates": pop.critic_updates,
            "matmul_dtype": s.matmul_dtype, "compile": s.compile, "compiled": pop.compiled, "compile_s": pop.compile_s,
            "backends": pop.backends,
            "timings": {k: round(v, 3) for k, v in timings.items()},  # the population's, shared by its members
        },
        checkpoint=state_dict_bytes(pop.actor_checkpoint(p)),
        artifacts=artifacts,
    )

