"""Executors: where the episode groups of one evaluation or of a whole sweep run.

`local` (the default) runs them in this machine's worker processes; `ray` on a Ray cluster (the optional extra
`rtidp[ray]`): a local Ray instance, the cluster the environment names (`auto`) or one at an address. A task is one
group of seeds of one evaluation (a cell); its result is the same typed EpisodeGroup wherever it ran, because every
episode's randomness comes from its group's seeds and the spec only. Between the driver and Ray's workers only plain
data travels (dicts of numbers, strings and lists, and the policy file's bytes, put in the object store once and
copied to each node's disk once); Ray's own serialiser carries them, so a cluster is a trusted place.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import torch

from rtidp.control.controller import RTIController
from rtidp.envs.disturb import Disturbance
from rtidp.evaluate.cache import file_digest
from rtidp.evaluate.results import EpisodeGroup, EpisodeResult
from rtidp.evaluate.rollout import EvalConfig, run_group
from rtidp.interop import load_policy_any
from rtidp.sampling.factory import SamplerSpec

EXECUTORS = ("local", "ray")
RAY_EXTRA = "rtidp[ray]"
POLICY = "policy"  # the name of a policy's copy on a node
DEFAULT_RETRIES = 3  # Ray: runs again of a task whose worker process died (a crash, a kill, a lost node)


@dataclass(frozen=True)
class Task:
    """One group of episodes of one evaluation: `cell` indexes the evaluations handed to Executor.run."""

    cell: int
    seeds: tuple[int, ...]


class Executor(Protocol):
    """Runs tasks, yielding each with its EpisodeGroup as it finishes (in any order)."""

    name: str

    def settle(self, cfg: EvalConfig) -> EvalConfig:
        """The evaluation as this executor runs it (e.g. Ray's threads per task), before it is checked and resolved."""
        ...

    def run(self, cells: Sequence[EvalConfig], tasks: Sequence[Task]) -> Iterator[tuple[Task, EpisodeGroup]]: ...


class Worker:
    """One process's loaded policies and controllers, by what builds them: a controller is built once per process
    and evaluation, then runs every group of it that reaches this process."""

    def __init__(self) -> None:
        self.entries: dict[tuple[Any, ...], list[Any]] = {}  # key -> [policy, controller, groups run]

    def run(self, cfg: EvalConfig, seeds: Sequence[int]) -> EpisodeGroup:
        torch.set_num_threads(cfg.threads())
        key = (str(cfg.checkpoint), repr(cfg.sampler), cfg.n_action_steps, cfg.backend, cfg.trust_pickle)
        if key not in self.entries:
            policy = load_policy_any(cfg.checkpoint, cfg.trust_pickle)
            controller = RTIController.from_policy(policy, cfg.sampler, cfg.n_action_steps, backend=cfg.backend)
            self.entries[key] = [policy, controller, 0]
        entry = self.entries[key]
        group = run_group(entry[0], entry[1], list(seeds), cfg, latency_warmed_up=entry[2] > 0)
        entry[2] += 1
        return group


# ----- local: this machine's processes -----
_PROCESS: dict[str, Any] = {}  # a pool or Ray worker process: its Worker and (pool) the sweep's evaluations


def _init_pool_worker(cells: list[EvalConfig]) -> None:
    """A pool worker: Ctrl-C is the parent's to handle (one line, not a traceback per worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _PROCESS.update(cells=cells, worker=Worker())


def _pool_work(item: tuple[int, Task]) -> tuple[int, EpisodeGroup]:
    i, task = item
    return i, _PROCESS["worker"].run(_PROCESS["cells"][task.cell], task.seeds)


@dataclass
class LocalExecutor:
    """`workers` spawned processes (one: this process), each taking the next task as it finishes one."""

    workers: int = 2
    name: str = "local"

    def settle(self, cfg: EvalConfig) -> EvalConfig:
        return cfg

    def run(self, cells: Sequence[EvalConfig], tasks: Sequence[Task]) -> Iterator[tuple[Task, EpisodeGroup]]:
        if not tasks:
            return
        if self.workers <= 1:
            here = Worker()  # this run's own: a later run loads the checkpoint again (its file may have changed)
            for t in tasks:
                yield t, here.run(cells[t.cell], t.seeds)
            return
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(self.workers, len(tasks)), initializer=_init_pool_worker, initargs=(list(cells),)) as pool:
            for i, group in pool.imap_unordered(_pool_work, list(enumerate(tasks))):
                yield tasks[i], group


# ----- ray: a cluster -----
def import_ray() -> Any:
    """The ray module, or a one-line error naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise ValueError(f"--executor ray needs Ray, which is not installed: pip install '{RAY_EXTRA}'") from None
    return ray


def config_to_dict(cfg: EvalConfig) -> dict[str, Any]:
    """An evaluation as plain data (the sampler as SamplerSpec.to_dict, the disturbance as its fields)."""
    d = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    d["sampler"] = cfg.sampler.to_dict()
    d["disturb"] = None if cfg.disturb is None else dataclasses.asdict(cfg.disturb)
    return d


def config_from_dict(d: dict[str, Any]) -> EvalConfig:
    return EvalConfig(**{**d, "sampler": SamplerSpec.from_dict(d["sampler"]),
                         "disturb": None if d["disturb"] is None else Disturbance(**d["disturb"])})


def group_to_dict(g: EpisodeGroup) -> dict[str, Any]:
    return dataclasses.asdict(g)


def group_from_dict(d: dict[str, Any]) -> EpisodeGroup:
    return EpisodeGroup(**{**d, "episodes": [EpisodeResult(**e) for e in d["episodes"]]})


def policy_files(path: str | Path) -> dict[str, bytes]:
    """A policy's files by the relative paths of its node copy: a file as `policy<suffix>`, a folder (a LeRobot
    policy) as policy/<relative path> (the suffix or the folder is what tells the loader its format)."""
    p = Path(path)
    if not p.is_dir():
        return {POLICY + p.suffix: p.read_bytes()}
    return {f"{POLICY}/{f.relative_to(p).as_posix()}": f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}


def node_copy(digest: str, name: str, box: list[Any], root: Path | None = None) -> Path:
    """This node's copy of a shipped policy (`name`: policy_files' top name), written from the object store the
    first time a task here needs it.

    box: [the ObjectRef of policy_files' dict] (boxed, so Ray fetches the bytes only when the copy is missing)."""
    root = root or Path(tempfile.gettempdir()) / "rtidp-ray"
    home = root / f"{digest}{Path(name).suffix or '-folder'}"
    if not (home / ".complete").exists():
        import ray

        tmp = Path(tempfile.mkdtemp(prefix=f".{digest}-", dir=_mkdir(root)))
        for rel, data in ray.get(box[0]).items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
        (tmp / ".complete").write_bytes(b"")
        try:
            os.replace(tmp, home)  # another worker of this node may have won the race: its copy is the same
        except OSError:
            pass
    return home / name


def _mkdir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _ray_task(cfg: dict[str, Any], seeds: list[int], digest: str, name: str, box: list[Any]) -> dict[str, Any]:
    """One task on a Ray worker: the node's copy of the policy, this process's controllers, one episode group."""
    worker = _PROCESS.setdefault("worker", Worker())
    path = node_copy(digest, name, box)
    return group_to_dict(worker.run(config_from_dict({**cfg, "checkpoint": str(path)}), seeds))


@dataclass
class RayExecutor:
    """Tasks on a Ray cluster, each taking the evaluation's --threads CPUs (default 1).

    address: None starts a local Ray instance; "auto" joins the cluster this machine or $RAY_ADDRESS names; else
    HOST:PORT or ray://HOST:PORT. A task whose worker process dies is run again, at most max_retries times; an error
    of the evaluation itself is not retried."""

    address: str | None = None
    max_retries: int = DEFAULT_RETRIES
    name: str = "ray"
    shipped: dict[tuple[str, str], Any] = field(default_factory=dict)  # (path, digest) -> ObjectRef: put once

    def settle(self, cfg: EvalConfig) -> EvalConfig:
        """Each task takes --threads CPUs, 1 by default (a node's cores are Ray's to share out, not cores / workers)."""
        return dataclasses.replace(cfg, threads_per_worker=cfg.threads_per_worker or 1)

    def connect(self) -> Any:
        ray = import_ray()
        if not ray.is_initialized():
            env = {k: v for k, v in os.environ.items() if k.startswith("RTIDP_")}  # e.g. the checkout's data paths
            kw: dict[str, Any] = dict(logging_level="WARNING", log_to_driver=False,
                                      runtime_env={"env_vars": env} if env else None)
            if self.address is None:
                ray.init(address="local", include_dashboard=False, **kw)
            else:
                ray.init(address=self.address, **kw)
        return ray

    def run(self, cells: Sequence[EvalConfig], tasks: Sequence[Task]) -> Iterator[tuple[Task, EpisodeGroup]]:
        if not tasks:
            return
        ray = self.connect()
        remote = ray.remote(_ray_task)
        pending: dict[Any, Task] = {}
        digests = {str(c.checkpoint): file_digest(c.checkpoint) for c in cells}  # read once per run, not per task
        for t in tasks:
            cfg = cells[t.cell]
            digest = digests[str(cfg.checkpoint)]
            if (str(cfg.checkpoint), digest) not in self.shipped:
                self.shipped[(str(cfg.checkpoint), digest)] = ray.put(policy_files(cfg.checkpoint))
            cfg = self.settle(cfg)
            ref = self.shipped[(str(cfg.checkpoint), digest)]
            plain = config_to_dict(cfg)
            run = remote.options(num_cpus=cfg.threads_per_worker, max_retries=self.max_retries, retry_exceptions=False)
            name = POLICY + ('' if Path(cfg.checkpoint).is_dir() else Path(cfg.checkpoint).suffix)
            pending[run.remote(plain, list(t.seeds), digest, name, [ref])] = t
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for r in done:
                    task = pending.pop(r)
                    try:
                        value = ray.get(r)
                    except ray.exceptions.RayTaskError as e:  # the evaluation's own error, as it was raised
                        raise (e.cause if isinstance(e.cause, Exception) else e) from None
                    yield task, group_from_dict(value)
        finally:
            for r in pending:  # interrupted, or a task failed: the rest stop too
                ray.cancel(r, force=True)


def make_executor(name: str = "local", workers: int = 2, address: str | None = None,
                  max_retries: int = DEFAULT_RETRIES) -> Executor:
    """The executor a command's --executor, --workers, --ray-address and --max-retries name (Ray checked here,
    before any work)."""
    if name not in EXECUTORS:
        raise ValueError(f"--executor must be one of {EXECUTORS}, got {name!r}")
    if not isinstance(max_retries, int) or isinstance(max_retries, bool) or not 0 <= max_retries <= 100:
        raise ValueError(f"--max-retries must be an integer from 0 to 100, got {max_retries!r}")
    if address is not None and not address.strip():
        raise ValueError("--ray-address is empty; give HOST:PORT, ray://HOST:PORT or auto (or leave it out)")
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address applies to --executor ray only")
        return LocalExecutor(workers)
    import_ray()
    return RayExecutor(address, max_retries)
