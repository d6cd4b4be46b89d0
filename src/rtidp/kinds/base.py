"""The policy-kind registry: each kind of policy (dp, sdp, cp, ...) declares in one module its config section, the
samplers its network serves, its default sampler, how its network sees time and its training objective, and
registers itself with `register_kind` (as LeRobot's `register_subclass`). Nothing outside rtidp.kinds branches on
a kind's name."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, ClassVar

from rtidp.config import register_section, require

if TYPE_CHECKING:
    import torch

    from rtidp.config import PolicyConfig
    from rtidp.model.policy import DiffusionPolicy
    from rtidp.sampling.base import Sampler, WarmSampler
    from rtidp.sampling.factory import SamplerSpec

Objective = Callable[["torch.Tensor", "torch.Tensor", "torch.Generator | None"], "torch.Tensor"]
"""(obs windows (B, T, O), raw actions (B, T, A), generator) -> training loss."""


class PolicyKind:
    """What one kind of policy is. Subclasses set the class attributes and override the hooks they need."""

    name: ClassVar[str]
    section: ClassVar[type | None] = None  # its config dataclass, stored in files under `name` (None: no section)
    samplers: ClassVar[tuple[str, ...]]  # SamplerSpec kinds its network serves
    time_cond: ClassVar[str] = "step"  # how the network sees time (rtidp.model.unet1d: step | per_position | step_stop)
    output: ClassVar[str] = "eps"  # what the network predicts: eps (DDPM noise; CP's F) | velocity (flow matching)
    description: ClassVar[str] = ""

    def default_spec(self, cfg: "PolicyConfig") -> "SamplerSpec":
        """The sampler a policy of this kind runs when none is named."""
        from rtidp.sampling.factory import SamplerSpec

        return SamplerSpec(self.samplers[0])

    def check_spec(self, spec: "SamplerSpec") -> None:
        """Refuse a sampler the network cannot serve (e.g. DDPM on a CP student)."""
        if spec.kind not in self.samplers:
            raise ValueError(f"sampler {spec.kind!r} does not run {self.name.upper()} policies; they run: "
                             f"{', '.join(self.samplers)}")
        if spec.solver is not None and self.output != "velocity":
            raise ValueError(f"solver {spec.solver!r} integrates a flow policy's ODE; {self.name.upper()} policies "
                             "take step_kind / first_kind")

    def check_n_action_steps(self, n_action_steps: int, cfg: "PolicyConfig") -> None:
        """Refuse an action count per prediction the kind's sampling cannot run (any, unless overridden)."""

    def make_samplers(self, spec: "SamplerSpec", cfg: "PolicyConfig") -> tuple["Sampler", "WarmSampler | None"]:
        """(first, warm) samplers of `spec` for a policy of config `cfg` (warm None: every prediction cold)."""
        raise NotImplementedError

    def embed_horizon(self, cfg: "PolicyConfig") -> int | None:
        """The horizon the time embedding spans (a level per position), None for one level per sample."""
        return None

    def time_inputs(self, t: torch.Tensor, batch: int, horizon: int) -> tuple[torch.Tensor, ...]:
        """The network's time arguments for a scalar level `t` (bench and trace examples)."""
        return (t,)

    def objective(self, policy: "DiffusionPolicy", load_policy: Callable[[str], "DiffusionPolicy"]) -> Objective:
        """The training loss of `policy` (load_policy: how a run reads another policy file, e.g. a teacher)."""
        return policy.compute_loss

    def noisy_levels(self, policy: "DiffusionPolicy", naction: torch.Tensor, noise: torch.Tensor,
                     generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(noisy sample, levels) of the epsilon-matching loss: one uniform level per sample."""
        import torch

        n_train = policy.noise_scheduler.config.num_train_timesteps
        t = torch.randint(0, n_train, (naction.shape[0],), generator=generator)
        return policy.noise_scheduler.add_noise(naction, noise, t), t

    def dp_weight(self, key: str, value: torch.Tensor, student: "DiffusionPolicy") -> tuple[str, torch.Tensor]:
        """A DP network's state-dict entry mapped onto a network of this kind (rtidp.model.init_from)."""
        return key, value


def require_global_cond(cfg: "PolicyConfig", kind: str) -> None:
    """A kind whose network takes the observations as global conditioning only (DP's obs inpainting is DP's)."""
    require(cfg.model.obs_as_global_cond, "model.obs_as_global_cond",
            f"must be true for {kind} policies (obs inpainting is DP's only)", cfg.model.obs_as_global_cond)


KINDS: dict[str, PolicyKind] = {}


def register_kind(cls: type[PolicyKind]) -> type[PolicyKind]:
    """Class decorator: make the kind known to configs (its section) and to every entry point."""
    if cls.name in KINDS:
        raise ValueError(f"policy kind {cls.name!r} is registered twice")
    KINDS[cls.name] = cls()
    register_section(cls.name, cls.section)
    return cls


def get_kind(name: str) -> PolicyKind:
    if name not in KINDS:
        raise ValueError(f"unknown policy kind {name!r}; known: {', '.join(KINDS)}")
    return KINDS[name]


def kind_of(cfg: "PolicyConfig | Any") -> PolicyKind:
    """The kind of a policy config (or of anything with a `.cfg` or `.method`)."""
    cfg = getattr(cfg, "cfg", cfg)
    return get_kind(cfg.method)


def sampler_kinds() -> tuple[str, ...]:
    """Every SamplerSpec kind some registered policy kind serves."""
    return tuple(dict.fromkeys(s for k in KINDS.values() for s in k.samplers))
