"""Checkpoint folders: only finite states are written, every kind of unusable checkpoint falls back
to an older one and is renamed aside, and rotation never deletes the newest usable checkpoint."""

import pathlib
import warnings

import pytest
import torch

from director import checkpoint as ckpt


def _state(step, value=1.0):
    return {"step": step, "agent": {"w": torch.full((2, 3), float(value))}}


def _fits(state):
    """A `use` that applies a state to a [2, 3] weight the way the trainer does."""
    weight = torch.zeros(2, 3)
    weight.copy_(state["agent"]["w"])  # RuntimeError on another shape, KeyError when missing


def _folder(tmp_path, keep=3, steps=(10, 20)):
    folder = ckpt.CheckpointDir(tmp_path / "checkpoints", keep=keep)
    for step in steps:
        folder.save(step, _state(step))
    return folder


def _names(folder):
    return sorted(p.name for p in folder.directory.iterdir())


def test_nonfinite_entries_names_the_tensors():
    state = {"a": torch.ones(2), "b": [torch.tensor([1.0, float("nan")]), {"c": torch.tensor(float("inf"))}],
             "d": float("nan"), "e": torch.arange(3)}
    assert ckpt.nonfinite_entries(state) == ["b.0", "b.1.c"]


def test_save_refuses_a_nonfinite_state_and_deletes_nothing(tmp_path):
    folder = _folder(tmp_path, keep=2)
    before = _names(folder)
    state = _state(30)
    state["agent"]["w"][1, 2] = float("nan")
    with pytest.raises(ckpt.CheckpointError, match="step 30: non-finite values in agent.w"):
        folder.save(30, state)
    assert _names(folder) == before


def _unreadable(path):
    path.write_bytes(path.read_bytes()[:20])


def _incomplete(path):
    ckpt.save(path, {"step": 20})


def _wrong_shape(path):
    ckpt.save(path, {"step": 20, "agent": {"w": torch.ones(4)}})


def _nonfinite(path):
    ckpt.save(path, _state(20, float("nan")))


@pytest.mark.parametrize("damage, reason", [(_unreadable, "corrupt"), (_incomplete, "incomplete"),
                                            (_wrong_shape, "incomplete"), (_nonfinite, "non-finite")])
def test_unusable_newest_checkpoint_falls_back_and_is_renamed_aside(tmp_path, damage, reason):
    folder = _folder(tmp_path)
    newest = folder.latest()
    damage(newest)
    with pytest.warns(RuntimeWarning) as record:
        path, state = folder.load_latest(use=_fits)
    messages = [str(w.message) for w in record]
    assert reason in messages[0] and "renamed the unusable checkpoint ckpt_000000000020.pt" in messages[1]
    assert state["step"] == 10 and path == folder.paths()[-1]
    assert _names(folder) == ["ckpt_000000000010.pt", "ckpt_000000000020.pt.unusable"]


def test_rotation_after_a_fallback_keeps_the_checkpoint_that_loaded(tmp_path):
    folder = _folder(tmp_path, keep=2, steps=(10, 20, 30))
    _unreadable(folder.latest())
    with pytest.warns(RuntimeWarning) as record:
        path, _ = folder.load_latest(use=_fits)
    assert len(record) == 2
    folder.save(25, _state(25))  # the resumed run's next checkpoint
    assert [p.name for p in folder.paths()] == [path.name, "ckpt_000000000025.pt"]
    folder.save(26, _state(26))
    assert [p.name for p in folder.paths()] == ["ckpt_000000000025.pt", "ckpt_000000000026.pt"]


def test_a_new_checkpoint_is_never_rotated_away_by_higher_numbered_files(tmp_path):
    folder = _folder(tmp_path, keep=1, steps=(50,))
    written = folder.save(10, _state(10))
    assert written.exists()


def test_when_no_checkpoint_fits_nothing_is_renamed_and_the_newest_error_is_raised(tmp_path):
    folder = _folder(tmp_path)
    before = _names(folder)

    def other_sizes(state):
        raise ckpt.CheckpointError("does not fit the agent built from this config")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ckpt.CheckpointError, match=r"ckpt_000000000020.pt: does not fit .*none of the 2"):
            folder.load_latest(use=other_sizes)
    assert _names(folder) == before


def test_set_aside_false_skips_without_renaming(tmp_path):
    folder = _folder(tmp_path)
    _unreadable(folder.latest())
    with pytest.warns(RuntimeWarning, match="corrupt") as record:
        _, state = folder.load_latest(use=_fits, set_aside=False)
    assert len(record) == 1
    assert state["step"] == 10 and len(folder.paths()) == 2


@pytest.mark.parametrize("where", ["reading", "applying"])
@pytest.mark.parametrize("error", [torch.cuda.OutOfMemoryError, MemoryError])
def test_running_out_of_memory_while_loading_is_raised_and_renames_nothing(tmp_path, monkeypatch, where, error):
    folder = _folder(tmp_path)
    before = _names(folder)
    if where == "reading":
        monkeypatch.setattr(torch, "load", lambda *args, **kwargs: (_ for _ in ()).throw(error("out of memory")))
        use = _fits
    else:
        class Short(torch.nn.Module):
            def load_state_dict(self, state, strict=True, assign=False):
                raise error("out of memory")
        use = lambda state: ckpt.load_into(Short(), state["agent"], "agent")  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "trying an older checkpoint"
        with pytest.raises(error, match="out of memory"):
            folder.load_latest(use=use)
    assert _names(folder) == before


def test_an_empty_folder_has_no_checkpoint(tmp_path):
    assert ckpt.CheckpointDir(tmp_path / "none").load_latest(use=_fits) is None


def test_the_folder_is_synced_after_the_rename_and_before_an_old_checkpoint_is_deleted(tmp_path, monkeypatch):
    # A rename is durable only once its folder is fsynced: a power cut after the deletion of the old checkpoint
    # must not leave neither the old nor the new one.
    import os
    folder = _folder(tmp_path, keep=1, steps=(10,))
    events = []
    real_fsync, real_replace, real_unlink = os.fsync, os.replace, os.unlink
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.path.isdir(f"/proc/self/fd/{fd}"))),
                                                 real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", pathlib.Path(b).name)),
                                                     real_replace(a, b))[1])
    monkeypatch.setattr(os, "unlink", lambda p: (events.append(("unlink", pathlib.Path(p).name)), real_unlink(p))[1])
    folder.save(20, _state(20))
    assert events == [("fsync", False), ("replace", "ckpt_000000000020.pt"), ("fsync", True),
                      ("unlink", "ckpt_000000000010.pt")]
    assert _names(folder) == ["ckpt_000000000020.pt"]


def test_a_file_system_that_cannot_sync_a_folder_still_saves(tmp_path, monkeypatch):
    import errno
    import os
    real_fsync = os.fsync

    def fsync(fd):
        if os.path.isdir(f"/proc/self/fd/{fd}"):
            raise OSError(errno.EINVAL, "Invalid argument")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    folder = _folder(tmp_path, keep=1, steps=(10, 20))
    assert _names(folder) == ["ckpt_000000000020.pt"]
