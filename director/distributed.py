"""Data-parallel training on several processes with torch.distributed (docs/distributed.md).

A run launched by `torchrun` (or any launcher that sets RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE,
MASTER_ADDR and MASTER_PORT) has one process per rank, each with its own envs, replay shard and batches.
The agent stays identical on every rank: gradients are averaged over the ranks before every optimiser
step (`average_gradients`), and the batch statistics that normalisers and adaptive scales fold in are
means over all ranks (`mean`). The training loop takes every decision that leads to a collective on all
ranks alike (`any_flags`, `all_true`); rank 0, the lead, alone writes metrics, videos and checkpoints
(`gather`, `from_lead`).

In a world of one process (no launcher, or WORLD_SIZE 1) every function here returns at once without
touching its arguments, so a single process computes exactly what it would without this module.

A collective that cannot complete, because another rank crashed or was killed (its connection closes)
or did not arrive within the timeout, raises `PeerLost` instead of waiting forever.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import os
import pickle
import sys
from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from director.config import DIST_BACKENDS, ConfigError

T = TypeVar("T")


class PeerLost(RuntimeError):
    """A collective failed: another rank crashed, was killed, or did not arrive within the timeout."""


class ConfigMismatch(RuntimeError):
    """The ranks of a run were started with different configs."""


@dataclasses.dataclass(frozen=True)
class World:
    """This process's place among the run's processes: rank `rank` of `size`, `local_rank` of `local_size`
    on its machine."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    local_size: int = 1
    timeout: float = 0.0  # seconds a collective may wait (0: no process group)

    @property
    def lead(self) -> bool:
        return self.rank == 0


_world = World()


def world() -> World:
    return _world


def active() -> bool:
    """Whether this process trains together with others (a process group of more than one)."""
    return _world.size > 1


def launched() -> World:
    """The world the launcher describes in the environment; a world of one without a launcher."""
    def number(name: str, default: int) -> int:
        value = os.environ.get(name, "")
        try:
            return int(value) if value else default
        except ValueError:
            raise ConfigError(f"the environment variable {name}={value!r} is not an integer") from None

    size = number("WORLD_SIZE", 1)
    rank, local_rank = number("RANK", 0), number("LOCAL_RANK", 0)
    local_size = number("LOCAL_WORLD_SIZE", size)
    if not 0 <= rank < size or not 0 <= local_rank < local_size:
        raise ConfigError(f"RANK {rank}, LOCAL_RANK {local_rank} do not fit WORLD_SIZE {size}, "
                         f"LOCAL_WORLD_SIZE {local_size}")
    return World(rank, size, local_rank, local_size)


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank `rank`'s envs, replay and random streams: the run's seed on rank 0."""
    if rank == 0:
        return seed
    return int(np.random.SeedSequence([seed, rank]).generate_state(1)[0])


def rank_device(device: torch.device, where: World) -> torch.device:
    """A CUDA device without an index becomes the local rank's GPU (round robin when ranks outnumber GPUs)."""
    if device.type == "cuda" and device.index is None and where.size > 1:
        return torch.device("cuda", where.local_rank % torch.cuda.device_count())
    return device


def backend(device: torch.device, choice: str, where: World) -> str:
    """The process group's backend for ranks on `device` as configured (before `rank_device`, so that every rank
    chooses alike): gloo for CPU tensors; NCCL for CUDA tensors when every local rank has a GPU of its own
    (NCCL refuses two ranks on one GPU, so gloo then carries the CUDA tensors too)."""
    if choice not in DIST_BACKENDS:
        raise ConfigError(f"unknown dist.backend '{choice}'; known: {', '.join(DIST_BACKENDS)}")
    if device.type != "cuda":
        if choice == "nccl":
            raise ConfigError(f"dist.backend nccl needs CUDA devices, but the run is on {device}")
        return "gloo"
    gpus = torch.cuda.device_count()
    # `cuda` gives each local rank a GPU of its own (rank_device) when there are enough; `cuda:N`, GPU N to all.
    shared = where.local_size > gpus or (where.local_size > 1 and device.index is not None)
    if choice == "nccl" and shared:
        raise ConfigError(f"dist.backend nccl needs one GPU per rank, but {where.local_size} ranks share this "
                         f"machine's {gpus} GPU(s) ({device}); use dist.backend gloo or auto")
    if choice == "gloo" or shared:
        return "gloo"
    return "cpu:gloo,cuda:nccl"  # host-side agreement and objects through gloo, GPU tensors through NCCL


def start(where: World, device: torch.device, choice: str = "auto", timeout: float = 600.0,
          configured: torch.device | None = None) -> World:
    """Joins the run's process group (the launcher's env:// rendezvous); nothing for a world of one.

    `device` is this rank's (after `rank_device`), `configured` the device the config names (the default: the
    same), from which the backend is chosen.

    `timeout` bounds the rendezvous and every collective: a rank that does not arrive within it makes
    the others raise PeerLost. With NCCL, collectives then block the host until they finish or time out
    (TORCH_NCCL_BLOCKING_WAIT), so the timeout raises here instead of aborting the process.
    """
    global _world
    if where.size == 1:
        return where
    name = backend(device if configured is None else configured, choice, where)
    # Before the group exists: torch._dynamo (which the first torch.optim optimiser imports) keeps references
    # to the process group that exists at its import, and a group it holds survives stop(); its gloo threads
    # are then freed during the interpreter's shutdown, and one still releasing a collective's tensors aborts
    # the process there.
    import torch._dynamo  # noqa: F401
    if "nccl" in name:
        os.environ.setdefault("TORCH_NCCL_BLOCKING_WAIT", "1")
        torch.cuda.set_device(device)
    try:
        with _collective(f"joining the {where.size} processes of the run", timeout):
            dist.init_process_group(name, timeout=datetime.timedelta(seconds=timeout), rank=where.rank,
                                    world_size=where.size)
    except ValueError as error:  # the rendezvous's variables are missing or wrong
        raise ConfigError(f"cannot join the {where.size} processes of the run: {error}; start it with torchrun, "
                          f"or set MASTER_ADDR and MASTER_PORT for every process") from None
    _world = dataclasses.replace(where, timeout=timeout)
    return _world


def stop() -> None:
    """Leaves the process group (also after a PeerLost); the process is a world of one again."""
    global _world
    if dist.is_available() and dist.is_initialized():
        with contextlib.suppress(RuntimeError):
            dist.destroy_process_group()
    _world = World()


def forwarded_signals() -> bool:
    """Whether a launcher passes its signals on to this process: torchrun does (Ctrl-C then reaches each
    rank twice, from the terminal and from torchrun), and kills the ranks that do not stop in time."""
    return active() or "TORCHELASTIC_RUN_ID" in os.environ


def quiet_unless_lead() -> None:
    """Sends the standard output of every rank but the lead to /dev/null (warnings and errors stay)."""
    if launched().rank > 0:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - open for the rest of the process


@contextlib.contextmanager
def _collective(what: str, timeout: float | None = None):
    try:
        yield
    except RuntimeError as error:  # gloo and NCCL raise RuntimeError subclasses for a closed or silent peer
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        if reason.startswith("[") and "] " in reason:  # '[.../gloo/transport/tcp/pair.cc:553] Connection closed'
            reason = reason.split("] ", 1)[1]
        seconds = _world.timeout if timeout is None else timeout
        raise PeerLost(f"lost contact with the other ranks while {what} ({reason}): a rank crashed, was "
                       f"killed, or did not arrive within dist.timeout ({seconds:g} s)") from error


# --- the agent's tensors -----------------------------------------------------------------------

def mean(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The tensors averaged over the ranks (one all-reduce, in the first tensor's dtype); as given alone."""
    if not active():
        return tensors
    flat = torch.cat([t.detach().reshape(-1).to(tensors[0].dtype) for t in tensors])
    with _collective("averaging statistics"):
        dist.all_reduce(flat)
    flat.div_(_world.size)
    return tuple(part.view_as(t).to(t.dtype) for part, t in zip(flat.split([t.numel() for t in tensors]), tensors))


def average_gradients(params: list[nn.Parameter], loss: torch.Tensor) -> torch.Tensor:
    """Replaces each parameter's `.grad` by its mean over the ranks, in one all-reduce; returns the mean loss.

    A parameter without a gradient counts as a zero one and gets the mean when some rank has one (else
    it stays without). All ranks then hold the same gradients to the bit, so clipping, the finite check
    and the Adam step agree everywhere. Only called when `active()`.
    """
    device = loss.device
    has = [p.grad is not None for p in params]
    grads = [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).float() for p in params]
    flat = torch.cat([loss.detach().reshape(1).float(), torch.tensor(has, dtype=torch.float32, device=device),
                      *grads])
    with _collective("averaging gradients"):
        dist.all_reduce(flat)
    flat.div_(_world.size)
    anyone = flat[1:1 + len(params)].cpu() > 0
    parts = flat[1 + len(params):].split([p.numel() for p in params])
    for param, part, present in zip(params, parts, anyone.tolist()):
        if not present:
            param.grad = None
        elif param.grad is None:
            param.grad = part.view_as(param).to(param.dtype, copy=True)
        else:  # into the gradient's own memory: the later steps then compute as in a single process
            param.grad.copy_(part.view_as(param))
    return flat[0]


def share_module(module: nn.Module) -> None:
    """Copies rank 0's parameters and buffers into every rank's `module` (the same initial weights)."""
    if not active():
        return
    with _collective("sharing the initial weights"), torch.no_grad():
        for tensor in [*module.parameters(), *module.buffers()]:
            dist.broadcast(tensor, src=0)


# --- agreement on the host ---------------------------------------------------------------------

def any_flags(*flags: int) -> list[int]:
    """The maximum of each integer over the ranks (flags raised anywhere are raised everywhere)."""
    if not active():
        return list(flags)
    values = torch.tensor(flags, dtype=torch.int64)  # on the host: travels through gloo
    with _collective("agreeing on the next step"):
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
    return values.tolist()


def all_true(flag: bool) -> bool:
    """Whether `flag` holds on every rank."""
    return not any_flags(int(not flag))[0]


def gather(value: T) -> list[T] | None:
    """Every rank's (picklable, CPU) `value` on the lead, in rank order; None on the other ranks."""
    if not active():
        return [value]
    found = [None] * _world.size if _world.lead else None
    with _collective("gathering the ranks' states"):
        dist.gather_object(value, found, dst=0)
    return found


def all_gather(value: T) -> list[T]:
    """Every rank's (picklable, CPU) `value` on every rank, in rank order."""
    if not active():
        return [value]
    found = [None] * _world.size
    with _collective("exchanging the ranks' states"):
        dist.all_gather_object(found, value)
    return found


def from_lead(produce: Callable[[], T]) -> T:
    """`produce()` on the lead; every rank returns its (picklable) result or raises the error it raised.

    For what the lead alone does to the logdir (take its lock, write a checkpoint): the other ranks
    learn the outcome, so an error stops every rank with the same message.
    """
    if not active():
        return produce()
    outcome: list[Any] = [None]
    if _world.lead:
        try:
            outcome[0] = (True, produce())
        except Exception as error:  # sent to the other ranks, raised again here below
            outcome[0] = (False, error if _picklable(error) else RuntimeError(f"{type(error).__name__}: {error}"))
    with _collective("waiting for rank 0"):
        dist.broadcast_object_list(outcome, src=0)
    done, value = outcome[0]
    if not done:
        raise value
    return value


def _picklable(value: Any) -> bool:
    try:
        pickle.loads(pickle.dumps(value))
    except Exception:  # pickling raises many types
        return False
    return True


def raise_if_any(error: BaseException | None, what: str) -> None:
    """Every rank raises when some rank has an `error` (the first one's type, every rank's message)."""
    if not active():
        if error is not None:
            raise error
        return
    errors = all_gather(None if error is None else (type(error), str(error)))
    failed = [(rank, found) for rank, found in enumerate(errors) if found is not None]
    if not failed:
        return
    kind = failed[0][1][0]
    message = "; ".join(f"rank {rank}: {text}" for rank, (_, text) in failed)
    raise (error if error is not None and len(failed) == 1 else _rebuilt(kind, f"{what}: {message}"))


def _rebuilt(kind: type, message: str) -> BaseException:
    try:
        return kind(message)
    except TypeError:  # an exception type that takes other arguments
        return RuntimeError(message)


def check_same(values: dict, what: str) -> None:
    """Raises ConfigMismatch on every rank when some rank's `values` differ from the lead's."""
    lead = from_lead(lambda: values)
    differ = sorted(key for key in set(values) | set(lead) if values.get(key) != lead.get(key))
    raise_if_any(ConfigMismatch(f"{what} differs from rank 0's in {', '.join(differ[:5])}") if differ else None,
                 f"the ranks were started with different {what}s")


def to_cpu(tree: Any) -> Any:
    """A copy of a nested state (dicts, lists, tuples) with every tensor on the host, to send to another rank."""
    if isinstance(tree, dict):
        return {key: to_cpu(value) for key, value in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_cpu(value) for value in tree)
    if torch.is_tensor(tree):
        return tree.detach().cpu()
    return tree


def summed(dicts: Iterable[dict[str, float]]) -> dict[str, float]:
    """Key-wise sums of counters, e.g. the replay and driver statistics of every rank."""
    total: dict[str, float] = {}
    for values in dicts:
        for key, value in values.items():
            total[key] = total.get(key, 0) + value
    return total
