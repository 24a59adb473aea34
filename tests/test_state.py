"""What a checkpoint holds (director/run/state.py): the registry of named parts and its small parts."""

import math

import pytest
import torch

from director.checkpoint import CheckpointError
from director.run.state import Attribute, CudaRNG, PendingMetrics, RunState, Saved, TorchRNG, keep


class Counter:
    def __init__(self, value=0):
        self.value = value

    def state_dict(self):
        return {"value": self.value}

    def load_state_dict(self, state):
        self.value = int(state["value"])


class Owner:
    step = 0
    logged = -1


def test_parts_are_saved_and_restored_by_name():
    owner, counter = Owner(), Counter(5)
    state = RunState()
    state.add(step=Attribute(owner, "step"), counter=counter, config=Saved({"seed": 1}))
    owner.step = 42
    saved = state.state_dict()
    assert saved == {"step": 42, "counter": {"value": 5}, "config": {"seed": 1}}
    other_owner, other_counter = Owner(), Counter()
    restored = RunState()
    restored.add(step=Attribute(other_owner, "step"), counter=other_counter, config=Saved(None))
    restored.load_state_dict(saved)
    assert other_owner.step == 42 and other_counter.value == 5
    assert restored.state_dict()["config"] is None  # a saved value is for readers, loading leaves it


def test_optional_parts_that_a_checkpoint_lacks_keep_their_value_or_run_their_handler():
    owner = Owner()
    state = RunState()
    state.add(step=Attribute(owner, "step"))
    state.add(counter=Counter(3), missing=keep)
    state.add(logged=Attribute(owner, "logged"), missing=lambda: setattr(owner, "logged", owner.step))
    state.load_state_dict({"step": 9, "counter": None})  # None: saved by a run that had no such part
    assert owner.step == 9 and state.parts["counter"].value == 3 and owner.logged == 9


def test_a_missing_required_part_or_a_part_that_does_not_fit_fails_naming_it():
    state = RunState()
    state.add(step=Attribute(Owner(), "step"), counter=Counter())
    with pytest.raises(CheckpointError, match="has no counter"):
        state.load_state_dict({"step": 1})
    with pytest.raises(CheckpointError, match="does not fit the counter"):
        state.load_state_dict({"step": 1, "counter": {"other": 2}})


def test_torch_rng_round_trip():
    part = TorchRNG()
    saved = part.state_dict()
    first = torch.rand(3)
    part.load_state_dict(saved)
    assert torch.equal(torch.rand(3), first)


def test_pending_metrics_are_means_of_their_scalars_and_survive_a_checkpoint():
    pending = PendingMetrics()
    pending.add({"loss": torch.tensor(1.0), "image": torch.zeros(4, 4, 3)}, "train/")
    pending.add({"loss": 3.0, "nan": float("nan")}, "train/")
    pending.add({"nan": float("nan"), "mixed": 2.0})
    pending.add({"mixed": float("nan")})
    saved = pending.state_dict()  # scalars only: a checkpoint holds no images
    assert set(saved) == {"train/loss", "train/image", "train/nan", "nan", "mixed"}
    assert saved["train/loss"] == [1.0, 3.0] and saved["train/image"] == [] and saved["mixed"][0] == 2.0
    assert math.isnan(saved["nan"][0]) and math.isnan(saved["mixed"][1])
    restored = PendingMetrics()
    restored.load_state_dict(saved)
    means = restored.means()
    assert means["train/loss"] == 2.0 and means["mixed"] == 2.0  # NaNs are ignored unless all are NaN
    assert math.isnan(means["nan"]) and "train/image" not in means  # not a scalar: not logged as one
    assert restored.means() == {}  # emptied by reading


class FakeCuda:
    """torch.cuda's generators on `count` devices, each state a one-element uint8 tensor."""

    def __init__(self, monkeypatch, count):
        self.states = [torch.tensor([i], dtype=torch.uint8) for i in range(count)]
        for name, value in {"is_available": lambda: True, "device_count": lambda: len(self.states),
                            "current_device": lambda: 0, "get_rng_state_all": lambda: list(self.states),
                            "set_rng_state_all": self.set_all, "set_rng_state": self.set}.items():
            monkeypatch.setattr(torch.cuda, name, value)

    def set_all(self, states):
        self.states = list(states)

    def set(self, state, device):
        self.states[device] = state


def test_the_runs_cuda_generator_continues_on_another_device_and_another_number_of_them(monkeypatch):
    trained = FakeCuda(monkeypatch, 1)
    trained.states[0] = torch.tensor([42], dtype=torch.uint8)  # cuda:0 after training
    saved = CudaRNG("cuda").state_dict()
    resumed = FakeCuda(monkeypatch, 2)  # a machine with two GPUs, the run on the second
    CudaRNG("cuda:1").load_state_dict(saved)
    assert resumed.states[1].tolist() == [42]
    same = FakeCuda(monkeypatch, 2)
    CudaRNG("cuda:0").load_state_dict([torch.tensor([7], dtype=torch.uint8)] * 2)  # an earlier version's list
    assert [s.tolist() for s in same.states] == [[7], [7]]
    assert CudaRNG("cpu").state_dict()["device"] is None  # a run on the CPU uses none of them
