"""Step-list search: the smallest RTI step list (by NFE) whose closed-loop success is within a tolerance of DP's.

Each candidate costs a full evaluation (minutes on a robosuite task), so the candidates, sorted by NFE
(= list length), are bisected on the assumption that success grows with the list: a list that meets the
target sends the search down, one that fails sends it up and nothing below it is tried again. Every
finished evaluation, DP's included, is stored in an EvalCache keyed by the checkpoint's digest, the
sampler and the seeds, so an interrupted search resumes where it stopped. The evaluation function is
injectable (default: rtidp.evaluate.sweep.evaluate; `rtidp search-steps --executor ray` runs each on a Ray cluster), which is how the bisection is unit-tested.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from rtidp.evaluate.cache import EvalCache, eval_key
from rtidp.evaluate.results import EvalSummary
from rtidp.evaluate.rollout import EvalConfig, group_per_worker
from rtidp.sampling.factory import SamplerSpec
from rtidp.sampling.rti import parse_steps
from rtidp.sampling.specfile import save_spec
from rtidp.validate import finite_nonneg, int_list, nonneg_int, positive_int, positive_number

DEFAULT_KS = (0, 1, 2, 4, 6, 9, 12, 15, 18)  # candidate K': lists [K'..0]
DP_SPEC = SamplerSpec("ddpm")  # the reference: the policy's full DDPM denoise, executing its own chunk
MET_EPS = 1e-9  # success rates are ratios of episode counts: compare with a little slack

Evaluator = Callable[[EvalConfig], EvalSummary]
Sweeper = Callable[[list[EvalConfig]], list[EvalSummary]]  # several evaluations at once (rtidp.evaluate.sweep.run_sweep)
StepList = tuple[int, ...]


def quiet_evaluate(cfg: EvalConfig) -> EvalSummary:
    """rtidp.evaluate.sweep.evaluate without its progress bar, on a local pool (the default evaluator)."""
    from rtidp.evaluate.sweep import evaluate

    return evaluate(cfg, progress=False)


def lists_from_ks(ks: tuple[int, ...] | list[int]) -> tuple[StepList, ...]:
    """[K'..0] for every K' in `ks`."""
    return tuple(tuple(range(int(k), -1, -1)) for k in ks)


DEFAULT_CANDIDATES = lists_from_ks(DEFAULT_KS)


def parse_candidates(text: str) -> tuple[StepList, ...]:
    """'0;1,0;2,1,0' -> ((0,), (1, 0), (2, 1, 0)): semicolon-separated lists of comma-separated timesteps."""
    out = []
    for part in text.split(";"):
        if not part.strip():
            continue
        try:
            steps = list(int_list(part))
        except ValueError:
            raise ValueError(f"candidate {part.strip()!r} is not a comma-separated list of integers") from None
        out.append(tuple(parse_steps(steps, max(steps, default=0) + 1)))
    if not out:
        raise ValueError(f"no candidate step list in {text!r}; expected e.g. '0;1,0;2,1,0'")
    return tuple(out)


def format_steps(steps: StepList) -> str:
    """'2,1,0' (the --rti-steps form), or '18..0' for long consecutive lists."""
    if len(steps) > 3 and list(steps) == list(range(steps[0], -1, -1)):
        return f"{steps[0]}..0"
    return ",".join(map(str, steps))


def default_cache_path(task: str) -> Path:
    """runs/eval_cache/<task>.jsonl, with robomimic tasks named as scripts/robomimic_compare.py names them (lift, can)."""
    return Path("runs") / "eval_cache" / f"{task.removesuffix('_lowdim')}.jsonl"


@dataclass(frozen=True)
class SearchSettings:
    """What to search: one policy, its candidate step lists and the seeds every candidate and DP are scored on."""

    checkpoint: str
    candidates: tuple[StepList, ...] = DEFAULT_CANDIDATES
    seed_start: int = 200000  # tuning seeds, disjoint from the results' 100000..
    episodes: int = 50
    tolerance: float = 0.05  # a list meets the target when its success >= DP's - tolerance
    max_steps: int | None = None  # episode cap (None: the task's)
    clip_factor: float | None = None  # RTI-clip's factor (None: the base spec's, bound to the policy when evaluated)
    n_action_steps: int | None = None  # actions per RTI prediction (None: base.default_n_action_steps, the policy's)
    base: SamplerSpec = field(default_factory=SamplerSpec.default)  # the warm start whose step list is searched
    workers: int = 2
    cache: Path | None = None  # JSON-lines record of finished evaluations (None: in memory only)
    trust_pickle: bool = False
    threads_per_worker: int | None = None  # torch threads per worker (None: cores / workers); not part of the key

    def __post_init__(self) -> None:
        lists = []
        for c in self.candidates:
            try:
                lists.append(tuple(parse_steps(list(c), max(c, default=0) + 1)))
            except (TypeError, ValueError) as e:
                raise ValueError(f"candidate step list {list(c)!r}: {e}") from None
        if not lists:
            raise ValueError("candidates: give at least one step list")
        object.__setattr__(self, "candidates", tuple(lists))
        if self.cache is not None:
            object.__setattr__(self, "cache", Path(self.cache))
        positive_int("episodes (--episodes)", self.episodes)
        nonneg_int("seed_start (--seed-start)", self.seed_start)
        positive_int("workers (--workers)", self.workers)
        for name, flag in (("n_action_steps", "--n-action-steps"), ("max_steps", "--max-steps"),
                           ("threads_per_worker", "--threads")):
            if getattr(self, name) is not None:
                positive_int(f"{name} ({flag})", getattr(self, name))
        finite_nonneg("tolerance (--tolerance)", self.tolerance)
        if self.clip_factor is not None:
            positive_number("clip_factor (--clip-factor)", self.clip_factor)
        if self.base.kind != "rti":
            raise ValueError(f"the searched sampler must be an rti spec, got {self.base.kind!r}")

    def ordered(self) -> tuple[StepList, ...]:
        """The distinct candidates sorted by NFE (list length), ties by the lists themselves."""
        return tuple(sorted(set(self.candidates), key=lambda s: (len(s), s)))

    def rti_spec(self, steps: StepList) -> SamplerSpec:
        """The base warm start with this step list (and --clip-factor, if given): only the steps change."""
        clip = self.base.clip_factor if self.clip_factor is None else self.clip_factor
        return replace(self.base, rti_steps=tuple(steps), clip_factor=clip)


@dataclass(frozen=True)
class Evaluation:
    """One finished evaluation, fresh or read back from the cache."""

    checkpoint: str
    sampler: SamplerSpec
    n_action_steps: int
    success: float
    nfe: float | None
    mean_steps: float  # env steps per episode
    wall_s: float | None
    from_cache: bool = False

    @property
    def steps(self) -> StepList:
        return tuple(self.sampler.rti_steps)

    def record(self) -> dict[str, Any]:
        """The cache's record (the format scripts/robomimic_compare.py has always stored)."""
        return {"sampler": self.sampler.label, "spec": self.sampler.to_dict(), "checkpoint": self.checkpoint,
                "n_action_steps": self.n_action_steps, "success_rate": self.success, "nfe": self.nfe,
                "wall_s": self.wall_s, "mean_steps": self.mean_steps}

    @classmethod
    def from_record(cls, r: dict[str, Any], from_cache: bool = True) -> "Evaluation":
        return cls(r["checkpoint"], SamplerSpec.from_dict(r["spec"]), int(r["n_action_steps"]), float(r["success_rate"]),
                   r.get("nfe"), float(r["mean_steps"]), r.get("wall_s"), from_cache)


@dataclass(frozen=True)
class SearchResult:
    """The chosen list, whether it met the target, and every evaluation the search made (sorted by NFE)."""

    chosen: StepList
    met: bool
    evaluated: tuple[Evaluation, ...]
    dp: Evaluation
    target: float
    settings: SearchSettings
    candidates: tuple[StepList, ...] = field(default=())

    def chosen_evaluation(self) -> Evaluation | None:
        return next((e for e in self.evaluated if e.steps == self.chosen), None)

    def evaluated_spec(self) -> SamplerSpec:
        """The chosen list's spec as it was evaluated (bound to the policy), else as the settings build it."""
        e = self.chosen_evaluation()
        return e.sampler if e is not None else self.settings.rti_spec(self.chosen)

    def n_action_steps(self) -> int | None:
        e = self.chosen_evaluation()
        return e.n_action_steps if e is not None else self.settings.n_action_steps

    def to_json(self) -> dict[str, Any]:
        s = self.settings
        return {
            "rti_steps": list(self.chosen), "met": self.met, "target": self.target, "tolerance": s.tolerance,
            "clip_factor": self.evaluated_spec().clip_factor, "n_action_steps": self.n_action_steps(),
            "checkpoint": s.checkpoint, "base": s.base.to_dict(),
            "seed_start": s.seed_start, "episodes": s.episodes, "max_steps": s.max_steps,
            "candidates": [list(c) for c in self.candidates], "dp": self.dp.record(),
            "evaluated": [{"rti_steps": list(e.steps), "success_rate": e.success, "nfe": e.nfe,
                           "mean_steps": e.mean_steps, "from_cache": e.from_cache} for e in self.evaluated],
        }


def evaluation_key(checkpoint: str, spec: SamplerSpec, n_action_steps: int, episodes: int, seed_start: int,
                   max_steps: int | None) -> str:
    """The cache key (unchanged from scripts/robomimic_compare.py, so its caches resume)."""
    return eval_key(checkpoint, spec.to_dict(), n_action_steps, episodes, seed_start, max_steps)


def eval_config(settings: SearchSettings, checkpoint: str, spec: SamplerSpec, n_action_steps: int | None) -> EvalConfig:
    """One evaluation on the settings' seeds (in groups of one per worker)."""
    return EvalConfig(checkpoint=checkpoint, sampler=spec, n_episodes=settings.episodes, seed_start=settings.seed_start,
                      n_action_steps=n_action_steps, workers=settings.workers,
                      batch=group_per_worker(settings.episodes, settings.workers), max_steps=settings.max_steps,
                      trust_pickle=settings.trust_pickle, threads_per_worker=settings.threads_per_worker)


def _evaluation(checkpoint: str, spec: SamplerSpec, n_action_steps: int | None, s: EvalSummary) -> Evaluation:
    ran = SamplerSpec.from_dict(s.sampler_spec) if s.sampler_spec else spec  # as bound to the policy
    n = s.n_action_steps if s.n_action_steps is not None else n_action_steps
    return Evaluation(checkpoint, ran, n, s.success_rate, s.nfe_per_prediction, s.mean_steps, s.eval_wall_time_s)


def evaluate_cached(settings: SearchSettings, checkpoint: str, spec: SamplerSpec, n_action_steps: int | None,
                    cache: EvalCache, evaluator: Evaluator = quiet_evaluate) -> Evaluation:
    """One evaluation on the settings' seeds, from the cache if it was run before, else run and recorded."""
    key = evaluation_key(checkpoint, spec, n_action_steps, settings.episodes, settings.seed_start, settings.max_steps)
    if (hit := cache.get(key)) is not None:
        return Evaluation.from_record(hit, from_cache=True)
    ev = _evaluation(checkpoint, spec, n_action_steps, evaluator(eval_config(settings, checkpoint, spec, n_action_steps)))
    cache.put(key, ev.record())
    return ev


def evaluate_together(settings: SearchSettings, items: list[tuple[SamplerSpec, int | None]], cache: EvalCache,
                      sweep: Sweeper) -> set[str]:
    """Evaluate the (spec, n_action_steps) items on the settings' checkpoint that the cache lacks, as one sweep, and
    record them; returns their cache keys."""
    todo: dict[str, tuple[SamplerSpec, int | None]] = {}
    for spec, n in items:
        key = evaluation_key(settings.checkpoint, spec, n, settings.episodes, settings.seed_start, settings.max_steps)
        if cache.get(key) is None:
            todo[key] = (spec, n)
    if todo:
        summaries = sweep([eval_config(settings, settings.checkpoint, spec, n) for spec, n in todo.values()])
        for (key, (spec, n)), s in zip(todo.items(), summaries):
            cache.put(key, _evaluation(settings.checkpoint, spec, n, s).record())
    return set(todo)


def dp_reference(settings: SearchSettings, evaluator: Evaluator = quiet_evaluate,
                 checkpoint: str | None = None) -> Evaluation:
    """DP's success (its full denoise, its own chunk) on the settings' seeds; `checkpoint` defaults to the settings'."""
    return evaluate_cached(settings, checkpoint or settings.checkpoint, DP_SPEC, None, EvalCache(settings.cache),
                           evaluator)


def search_steps(settings: SearchSettings, evaluator: Evaluator = quiet_evaluate, dp: Evaluation | None = None,
                 on_result: Callable[[Evaluation], None] | None = None, sweep: Sweeper | None = None) -> SearchResult:
    """Bisect the candidates (sorted by NFE) for the smallest one whose success >= DP's - tolerance.

    dp: the reference (default: DP on the settings' checkpoint, evaluated or cached first).
    on_result: called with each candidate's evaluation as it finishes (progress output).
    sweep: each round's candidate goes out together with the two the next round may need (and DP with the first),
    as one sweep (e.g. on a Ray cluster): the same path and choice as one at a time in about half the rounds; the
    look-ahead that was not needed stays in the cache.
    If no candidate meets the target, the best one tried is chosen (ties: the shorter) and `met` is False.
    """
    lists = settings.ordered()
    cache = EvalCache(settings.cache)
    fresh: set[str] = set()  # keys this search evaluated (a look-ahead read back is not "from cache")
    if sweep is not None and dp is None:
        fresh |= evaluate_together(settings, [(DP_SPEC, None)] + _round(settings, lists, 0, len(lists) - 1), cache, sweep)
    dp = dp or evaluate_cached(settings, settings.checkpoint, DP_SPEC, None, cache, evaluator)
    dp = dataclasses.replace(dp, from_cache=dp.from_cache and _key(settings, DP_SPEC, None) not in fresh)
    target = dp.success - settings.tolerance
    tried: list[Evaluation] = []
    lo, hi, first_met = 0, len(lists) - 1, None
    while lo <= hi:
        mid = (lo + hi) // 2
        if sweep is not None:
            fresh |= evaluate_together(settings, _round(settings, lists, lo, hi), cache, sweep)
        spec = settings.rti_spec(lists[mid])
        ev = evaluate_cached(settings, settings.checkpoint, spec, settings.n_action_steps, cache, evaluator)
        ev = dataclasses.replace(ev, from_cache=ev.from_cache and _key(settings, spec, settings.n_action_steps) not in fresh)
        tried.append(ev)
        if on_result is not None:
            on_result(ev)
        if ev.success >= target - MET_EPS:
            first_met, hi = mid, mid - 1
        else:
            lo = mid + 1
    tried.sort(key=lambda e: len(e.steps))
    if first_met is not None:
        chosen = lists[first_met]
    else:
        chosen = max(tried, key=lambda e: (e.success, -len(e.steps))).steps
    return SearchResult(chosen, first_met is not None, tuple(tried), dp, target, settings, lists)


def _key(settings: SearchSettings, spec: SamplerSpec, n: int | None) -> str:
    return evaluation_key(settings.checkpoint, spec, n, settings.episodes, settings.seed_start, settings.max_steps)


def _round(settings: SearchSettings, lists: tuple[StepList, ...], lo: int, hi: int) -> list[tuple[SamplerSpec, int | None]]:
    """A bisection round's candidate (the middle of lo..hi) and the two the next round may need."""
    mid = (lo + hi) // 2
    picks = [mid] + [m for m, ok in (((lo + mid - 1) // 2, lo <= mid - 1), ((mid + 1 + hi) // 2, mid + 1 <= hi)) if ok]
    return [(settings.rti_spec(lists[i]), settings.n_action_steps) for i in picks]


def cached_candidates(settings: SearchSettings) -> list[Evaluation]:
    """The candidates already evaluated in the cache (sorted by NFE), without running anything."""
    cache = EvalCache(settings.cache)
    out = []
    for steps in settings.ordered():
        key = evaluation_key(settings.checkpoint, settings.rti_spec(steps), settings.n_action_steps, settings.episodes,
                             settings.seed_start, settings.max_steps)
        if (hit := cache.get(key)) is not None:
            out.append(Evaluation.from_record(hit))
    return out


def format_search(result: SearchResult) -> str:
    """A markdown table of one search: every list evaluated, its NFE, success and episode length."""
    s = result.settings
    lines = [f"Step-list search, `{s.checkpoint}`, seeds {s.seed_start}..{s.seed_start + s.episodes - 1} "
             f"({s.episodes} episodes): DP (DDPM-100, 8 actions) success {result.dp.success:.2f}, "
             f"target >= {result.target:.2f}", "",
             "| steps | NFE | success | steps/episode | from cache | chosen |", "|---|---:|---:|---:|---|---|"]
    for e in result.evaluated:
        lines.append(f"| {list(e.steps)} | {len(e.steps)} | {e.success:.2f} | {e.mean_steps:.1f} | "
                     f"{'yes' if e.from_cache else ''} | {'**yes**' if e.steps == result.chosen else ''} |")
    if not result.met:
        lines.append(f"\nNo candidate reached the target; the best one tried, {list(result.chosen)}, is kept.")
    return "\n".join(lines) + "\n"


def save_search(result: SearchResult, path: str | Path, num_train_timesteps: int) -> None:
    """Write the chosen warm start as a sampler file (rtidp.sampling.specfile; `rtidp eval --rti-steps-file`), with
    every evaluation."""
    spec = result.evaluated_spec()
    report = {k: v for k, v in result.to_json().items() if k not in ("rti_steps", "n_action_steps")}
    save_spec(path, spec, result.n_action_steps(), num_train_timesteps, **report)
