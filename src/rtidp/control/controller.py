"""One closed-loop controller for a batch of environments: observation window, action queue, RTI state.

A caller feeds one observation per environment step and gets one action back; the controller decides
when to predict (its queue of `n_action_steps` actions ran out, or the environment was reset), keeps
the previous normalised chunk and how many of its actions ran, and warm-starts from them (RTI), or
denoises from scratch every time when no warm-start steps are given (plain Diffusion Policy). The first
prediction after a reset is always a full denoise. The paper's baselines run through the same loop: a Streaming
Diffusion Policy's buffer as the warm state (rtidp.sampling.streaming), a Consistency Policy's 1- or 3-step chain as
every prediction's full sample (rtidp.sampling.consistency). Nothing here creates a tensor on another device or
dtype than the observations'.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import torch
from diffusers import DDIMScheduler

from rtidp.control.history import ObsWindow
from rtidp.sampling.base import EpsFn
from rtidp.sampling.discrete import snap
from rtidp.sampling.full import FullSampler
from rtidp.sampling.noise import Schedule
from rtidp.sampling.rti import WarmStart

if TYPE_CHECKING:
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.factory import SamplerSpec


def default_spec(method: str) -> "SamplerSpec":
    """What a policy of `method` runs when no sampler is given (DP: RTI_DEFAULT; SDP: its buffer; CP: 1 step)."""
    from rtidp.sampling.factory import RTI_DEFAULT, SamplerSpec

    return RTI_DEFAULT if method == "dp" else SamplerSpec(method)


def _identity(chunk: torch.Tensor) -> torch.Tensor:
    return chunk


def _positive_int(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


class RTIController:
    """RTI-DP (or plain DP when `steps` is None) as `reset(mask)` + `select_action(obs)`.

    eps: the epsilon network, eps(sample (B, T, A), timestep, global_cond) -> noise (B, T, A).
    schedule: a NoiseConfig or the policy's own diffusers scheduler (DDPM or DDIM) object.
    action_dim: channels of the denoised sample (the action size; action + obs for inpainting policies).
    steps: RTI's warm-start timesteps, e.g. (2, 1, 0); None: every prediction is a full denoise.
    n_action_steps: actions handed out per prediction (RTI: 1, fully closed loop; DP: 8).
    obs_to_cond: observation window (B, To, O) -> global conditioning (B, C) (default: flattened).
    chunk_to_action: normalised chunk (B, T, A) -> executable actions (default: as is).
    action_start: index of the first executed action in a chunk (default To - 1, as DP and LeRobot).
    first_kind / first_steps: the full denoise (default: DDPM over all train steps; DDIM with the
    scheduler's own step count if `schedule` is a DDIMScheduler).
    guess, step_kind, discrete_dims, clip_factor, tail, escalate, escalate_steps: see rtidp.sampling.rti.WarmStart.
    generator: the random stream of every draw (None: torch's global one).
    ensemble: temporal ensembling (one action per prediction only): the executed action is the average of what
    the chunks of the last predictions planned for this step, weighted exp(-ensemble * age in steps)
    (0: plain mean; discrete dims: the weighted majority, snapped to +-1). None: the newest chunk's action.
    refresh: every `refresh`-th prediction of an episode is a full denoise again (None: only the first).
    """

    def __init__(
        self,
        eps: EpsFn,
        schedule: Schedule,
        n_obs_steps: int,
        horizon: int,
        action_dim: int,
        steps: Sequence[int] | None = (2, 1, 0),
        n_action_steps: int = 1,
        obs_to_cond: Callable[[torch.Tensor], torch.Tensor] | None = None,
        chunk_to_action: Callable[[torch.Tensor], torch.Tensor] | None = None,
        *,
        action_start: int | None = None,
        first_kind: str | None = None,
        first_steps: int | None = None,
        guess: str = "raw",
        step_kind: str = "ddpm",
        discrete_dims: Sequence[int] = (),
        clip_factor: float | None = None,
        obs_dim: int | None = None,
        generator: torch.Generator | None = None,
        tail: str = "repeat",
        escalate: float | None = None,
        escalate_steps: Sequence[int] | None = None,
        ensemble: float | None = None,
        refresh: int | None = None,
    ) -> None:
        if isinstance(schedule, DDIMScheduler) and first_kind is None:
            first_kind = "ddim"
            first_steps = schedule.num_inference_steps if first_steps is None else first_steps
        full = FullSampler(schedule, first_kind or "ddpm", first_steps)
        warm = None if steps is None else WarmStart(schedule, steps, guess, step_kind, discrete_dims, clip_factor,
                                                    tail, escalate, escalate_steps)
        self._setup(eps, full, warm, n_obs_steps, horizon, action_dim, n_action_steps, obs_to_cond,
                    chunk_to_action, action_start, obs_dim, generator, ensemble, discrete_dims, refresh)

    def _setup(self, eps: EpsFn, full: FullSampler, warm: WarmStart | None, n_obs_steps: int, horizon: int,
               action_dim: int, n_action_steps: int, obs_to_cond: Callable | None, chunk_to_action: Callable | None,
               action_start: int | None, obs_dim: int | None, generator: torch.Generator | None,
               ensemble: float | None = None, discrete_dims: Sequence[int] = (), refresh: int | None = None) -> None:
        self.eps = eps
        self.full = full  # the full denoise: an episode's first prediction, or every one without warm start
        self.warm = warm
        self.n_obs_steps = _positive_int("n_obs_steps", n_obs_steps)
        self.horizon = _positive_int("horizon", horizon)
        self.action_dim = _positive_int("action_dim", action_dim)
        self.n_action_steps = _positive_int("n_action_steps", n_action_steps)
        self.action_start = self.n_obs_steps - 1 if action_start is None else int(action_start)
        if not 0 <= self.action_start or self.action_start + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_action_steps {self.n_action_steps} from action_start {self.action_start} does not fit in the "
                f"horizon {self.horizon} (at most {self.horizon - self.action_start})"
            )
        if ensemble is not None:
            if isinstance(ensemble, bool) or not isinstance(ensemble, (int, float)) or not np.isfinite(ensemble):
                raise ValueError(f"ensemble must be a finite number (the decay per step of age), got {ensemble!r}")
            if self.n_action_steps != 1:
                raise ValueError(f"temporal ensembling executes one action per prediction, got n_action_steps {self.n_action_steps}")
        self.ensemble = None if ensemble is None else float(ensemble)
        self.refresh = None if refresh is None else _positive_int("refresh", refresh)
        self.discrete_dims = tuple(int(d) for d in discrete_dims)
        self.obs_dim = obs_dim
        self.device: torch.device | None = None  # the network's device when known (from_policy): obs must be there
        self.obs_to_cond = obs_to_cond or self._flatten_newest
        self.chunk_to_action = chunk_to_action or _identity
        self.generator = generator
        self.window = ObsWindow(self.n_obs_steps)
        self.reset()

    def _flatten_newest(self, window: torch.Tensor) -> torch.Tensor:
        """The default conditioning: the newest To observations, flattened to (B, To * O)."""
        return window[:, window.shape[1] - self.n_obs_steps :].reshape(window.shape[0], -1)

    @classmethod
    def from_policy(
        cls,
        policy: "DiffusionPolicy",
        spec: "SamplerSpec | None" = None,
        n_action_steps: int | None = None,
        eps: EpsFn | None = None,
        generator: torch.Generator | None = None,
        backend: str | None = None,
    ) -> "RTIController":
        """A controller for an rtidp policy (however it was loaded). spec None: rtidp.sampling.factory.RTI_DEFAULT
        (an SDP or CP policy: its own sampler, see default_spec).

        n_action_steps None: 1 for RTI, the policy's own (e.g. 8) for ddpm/ddim. backend: how the network and the
        warm step run (rtidp.deploy.CONTROLLER_BACKENDS; None: DEFAULT_BACKEND, the compiled graph,
        checked against eager when built; "eager" for plain PyTorch). eps: a stand-in for the policy's network
        (then the sampling loop runs in Python; backend must be None or "eager").
        """
        from rtidp.deploy import DEFAULT_BACKEND
        from rtidp.deploy.compiled import fast_samplers
        from rtidp.sampling.factory import make_samplers

        spec = spec or default_spec(policy.method)
        if n_action_steps is None:
            n_action_steps = spec.default_n_action_steps(policy.cfg.data.n_action_steps)
        if spec.kind == "sdp" and n_action_steps != policy.cfg.data.n_action_steps:
            raise ValueError(f"an SDP buffer executes its whole first chunk: n_action_steps must be "
                             f"{policy.cfg.data.n_action_steps}, got {n_action_steps}")
        spec.check_method(policy.method)
        if eps is not None:
            if backend not in (None, "eager"):
                raise ValueError(f"give eps or backend {backend!r}, not both")
            first, warm = make_samplers(spec, policy.cfg)
        else:
            eps, first, warm = fast_samplers(policy, spec, backend or DEFAULT_BACKEND)
        ctl = cls.__new__(cls)
        ctl._setup(
            eps, first, warm,
            policy.n_obs_steps, policy.horizon, policy.sample_dim, n_action_steps, policy.global_cond,
            policy.from_model_space, policy.action_start, policy.cfg.model.obs_dim, generator,
            spec.ensemble, policy.cfg.discrete.dims, spec.refresh,
        )
        ctl.device = next(policy.model.parameters()).device
        return ctl

    # ----- state -----
    def reset(self, mask: torch.Tensor | np.ndarray | Sequence[bool] | None = None) -> None:
        """Start new episodes: all environments (mask None; the batch size may then change) or those where
        `mask` (B,) is True. Their next observation fills the window and their next prediction is a full denoise."""
        if mask is None or self.queue_pos is None:
            if mask is not None:
                self._mask(mask)  # validated even when nothing was predicted yet
            self.window.reset()
            self.prev: torch.Tensor | None = None  # (B, T, A) last normalised chunk
            self.has_prev: torch.Tensor | None = None  # (B,) bool: prev holds this env's chunk
            self.n_warm: torch.Tensor | None = None  # (B,) warm starts since this env's last full denoise
            self.queue: torch.Tensor | None = None  # (B, n_action_steps, A) executable actions
            self.queue_pos: torch.Tensor | None = None  # (B,) next queued action (n_action_steps: empty)
            self.last_predicted: torch.Tensor | None = None  # (B,) bool: who predicted in the last call
            self.last_chunk: torch.Tensor | None = None  # raw chunks of the envs in last_predicted (in their order)
            self.last_nfe = 0.0  # network evaluations per predicting env in the last call
            self.last_nfe_each: torch.Tensor | None = None  # (n,) evaluations of each env in last_predicted
            self.plans: torch.Tensor | None = None  # ensemble: (B, L, L, A) executable parts of the last L chunks, newest first
            self.n_plans: torch.Tensor | None = None  # ensemble: (B,) how many of them belong to the current episode
            return
        m = self._mask(mask)
        self.window.reset(m)
        self.queue_pos = torch.where(m, self.n_action_steps, self.queue_pos)
        if self.has_prev is not None:
            self.has_prev = self.has_prev & ~m
        if self.n_plans is not None:
            self.n_plans = torch.where(m.to(self.n_plans.device), 0, self.n_plans)

    def _mask(self, mask: Any) -> torch.Tensor:
        m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask)
        n = self.window.n_envs
        if m.dtype != torch.bool:
            raise ValueError(f"reset mask must be boolean, got dtype {m.dtype}")
        if m.ndim != 1 or (n is not None and m.shape[0] != n):
            raise ValueError(f"reset mask must have shape ({n if n is not None else 'B'},), got {tuple(m.shape)}")
        return m.to(self.window.buf.device) if self.window.buf is not None else m

    # ----- acting -----
    def _obs(self, obs: Any) -> tuple[torch.Tensor, bool]:
        o = obs if isinstance(obs, torch.Tensor) else torch.as_tensor(np.asarray(obs))
        single = o.ndim == 1
        if single:
            o = o[None]
        if o.ndim != 2 or (self.obs_dim is not None and o.shape[1] != self.obs_dim):
            want = f"(B, {self.obs_dim})" if self.obs_dim is not None else "(B, obs_dim)"
            raise ValueError(f"obs must be the newest observation of each environment, shape {want}, got {tuple(o.shape)}")
        if self.device is not None and o.device != self.device:
            raise ValueError(f"obs is on {o.device} but the policy is on {self.device}; move the observations (obs.to(...))")
        if not o.is_floating_point():
            o = o.to(torch.float32)
        if not torch.isfinite(o).all():
            bad = torch.nonzero(~torch.isfinite(o).all(dim=1)).flatten().tolist()
            raise ValueError(f"obs contains NaN or inf (environments {bad})")
        return o, single

    def select_action(self, obs: Any) -> torch.Tensor:
        """The next action (B, A) for the newest observation (B, O); predicts where an env's queue is empty."""
        o, single = self._obs(obs)
        window = self.window.push(o)
        self._ensure_state(o)
        need = self.queue_pos >= self.n_action_steps  # type: ignore[operator]
        if bool(need.any()):
            self._predict(window, need)
        else:
            self.last_predicted = need
            self.last_nfe = 0.0
        rows = torch.arange(o.shape[0], device=o.device)
        action = self.queue[rows, self.queue_pos]  # type: ignore[index]
        self.queue_pos = self.queue_pos + 1  # type: ignore[operator]
        return action[0] if single else action

    def select_chunk(self, obs: Any) -> torch.Tensor:
        """Predict now for every environment and return its `n_action_steps` actions (B, n, A), all of which
        the caller is taken to execute before the next call."""
        o, single = self._obs(obs)
        chunk = self.predict(self.window.push(o))
        return chunk[0] if single else chunk

    def predict(self, window: torch.Tensor) -> torch.Tensor:
        """Predict now for every environment from a window (B, >=To, O) the caller keeps (as diffusion_policy's
        MultiStepWrapper does); returns the `n_action_steps` actions (B, n, A), all taken to be executed."""
        if not isinstance(window, torch.Tensor) or window.ndim != 3 or window.shape[1] < self.n_obs_steps:
            shape = tuple(window.shape) if isinstance(window, torch.Tensor) else type(window).__name__
            raise ValueError(f"window must be a (B, >={self.n_obs_steps}, obs_dim) tensor, got {shape}")
        self._obs(window[:, -1])  # shape and finiteness of the newest step
        if not torch.isfinite(window).all():
            raise ValueError("observation window contains NaN or inf")
        self._ensure_state(window[:, -1])
        self._predict(window, torch.ones(window.shape[0], dtype=torch.bool, device=window.device))
        self.queue_pos = torch.full_like(self.queue_pos, self.n_action_steps)  # type: ignore[arg-type]
        return self.queue.clone()  # type: ignore[union-attr]  # never a view of the state the next call updates

    def replan(self, window: torch.Tensor, n_executed: torch.Tensor | int) -> torch.Tensor:
        """Predict now from a window (B, >=To, O) when `n_executed` (B,) actions of the previous chunk ran since its
        observation (an asynchronous executor's count, which a late prediction makes > 1); returns the whole
        executable chunk (B, T, A) (its step `action_start` belongs to the window's newest observation)."""
        if not isinstance(window, torch.Tensor) or window.ndim != 3 or window.shape[1] < self.n_obs_steps:
            raise ValueError(f"window must be a (B, >={self.n_obs_steps}, obs_dim) tensor")
        self._obs(window[:, -1])
        self._ensure_state(window[:, -1])
        n = torch.as_tensor(n_executed, dtype=torch.long, device=self.queue_pos.device)  # type: ignore[union-attr]
        self.queue_pos = n.expand(window.shape[0]).clone()
        self._predict(window, torch.ones(window.shape[0], dtype=torch.bool, device=window.device))
        self.queue_pos = torch.full_like(self.queue_pos, self.n_action_steps)
        return self.last_chunk.clone()  # type: ignore[union-attr]

    def _ensure_state(self, o: torch.Tensor) -> None:
        if self.queue_pos is not None and self.queue_pos.shape[0] != o.shape[0]:
            raise ValueError(f"observation batch of {o.shape[0]} environments but the controller holds "
                             f"{self.queue_pos.shape[0]}; call reset() without a mask to start a new batch")
        if self.queue_pos is None:
            B = o.shape[0]
            self.queue_pos = torch.full((B,), self.n_action_steps, dtype=torch.long, device=o.device)
            self.has_prev = torch.zeros(B, dtype=torch.bool, device=o.device)
            self.n_warm = torch.zeros(B, dtype=torch.long, device=o.device)

    def _predict(self, window: torch.Tensor, need: torch.Tensor) -> None:
        """Predict the chunks of the environments in `need`: warm starts first, then full denoises."""
        everyone = bool(need.all())
        idx = torch.nonzero(need).flatten()
        win = window if everyone else window[idx]
        with torch.no_grad():  # an image policy's encoder would otherwise record a graph at every prediction
            cond = self.obs_to_cond(win)
        n = win.shape[0]
        shape = (n, self.horizon, self.action_dim)
        warm = torch.zeros(n, dtype=torch.bool, device=need.device)
        if self.warm is not None and self.prev is not None:
            warm = self.has_prev if everyone else self.has_prev[idx]  # type: ignore[index]
            if self.refresh is not None:
                warm = warm & ((self.n_warm if everyone else self.n_warm[idx]) < self.refresh - 1)  # type: ignore[index]
        executed = self.queue_pos if everyone else self.queue_pos[idx]  # type: ignore[index]
        g = self.generator
        if bool(warm.all()):
            prev = self.prev if everyone else self.prev[idx]  # type: ignore[index]
            out, nfe = self.warm.run(self.eps, prev, executed, cond, g)  # type: ignore[union-attr]
        elif not bool(warm.any()):
            out = self.full.sample(self.eps, cond, shape, g)
            nfe = torch.full((n,), float(self.full.nfe))
        else:
            out = torch.empty(shape, dtype=cond.dtype, device=cond.device)
            nfe = torch.full((n,), float(self.full.nfe))
            w = torch.nonzero(warm).flatten()
            f = torch.nonzero(~warm).flatten()
            out[w], nfe[w.cpu()] = self.warm.run(self.eps, self.prev[idx[w]], executed[w], cond[w], g)  # type: ignore[index, union-attr]
            out[f] = self.full.sample(self.eps, cond[f], (len(f), *shape[1:]), g)
        self.n_warm[idx] = torch.where(warm, self.n_warm[idx] + 1, 0)  # type: ignore[index]
        self.last_nfe_each = nfe
        self.last_nfe = float(nfe.mean())
        chunk = self.chunk_to_action(out)
        if not torch.isfinite(chunk).all():
            raise FloatingPointError(
                "the predicted actions contain NaN or inf: check the action normaliser (a zero scale?) and the network weights"
            )
        # a partial prediction only happens after everyone predicted once, so prev and queue exist then
        if self.warm is not None:
            if everyone:
                self.prev = out
                self.has_prev = torch.ones_like(need)
            else:
                self.prev[idx] = out  # type: ignore[index]
                self.has_prev[idx] = True  # type: ignore[index]
        acts = chunk[:, self.action_start : self.action_start + self.n_action_steps]
        if self.ensemble is not None:
            acts = self._ensembled(chunk, idx)
        if everyone:
            self.queue = acts
            self.queue_pos = torch.zeros_like(self.queue_pos)  # type: ignore[arg-type]
        else:
            self.queue = self.queue.clone()  # type: ignore[union-attr]
            self.queue[idx] = acts
            self.queue_pos = self.queue_pos.clone()  # type: ignore[union-attr]
            self.queue_pos[idx] = 0
        self.last_chunk = chunk
        self.last_predicted = need

    def _ensembled(self, chunk: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Record the new chunks of envs `rows` and return their ensembled action for this step (n, 1, A)."""
        plan = chunk[:, self.action_start :]  # (n, L, A): this step's action first
        B, (L, A) = self.queue_pos.shape[0], plan.shape[1:]  # type: ignore[union-attr]
        if self.plans is None or self.plans.shape != (B, L, L, A) or self.plans.dtype != plan.dtype:
            self.plans = torch.zeros((B, L, L, A), dtype=plan.dtype, device=plan.device)
            self.n_plans = torch.zeros(B, dtype=torch.long, device=plan.device)
        self.plans[rows] = torch.cat([plan[:, None], self.plans[rows, :-1]], dim=1)
        self.n_plans[rows] = (self.n_plans[rows] + 1).clamp(max=L)  # type: ignore[index]
        age = torch.arange(L, device=plan.device)
        # the chunk predicted `age` steps ago planned this step at its index `age`
        planned = self.plans[rows][:, age, age]  # (n, L, A)
        w = torch.exp(-self.ensemble * age.to(plan.dtype))[None, :] * (age[None, :] < self.n_plans[rows][:, None])  # type: ignore[operator, index]
        act = (w[:, :, None] * planned).sum(1) / w.sum(1, keepdim=True)
        if self.discrete_dims:
            act = snap(act, self.discrete_dims)
        return act[:, None]
