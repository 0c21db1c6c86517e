"""The shared checkpoint write order and consistency check, on tiny tensor dicts (no training)."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from vertiadaptor import checkpoints
from vertiadaptor.errors import InputError


def _save(run_dir, step: int, value: float = 0.0) -> None:
    """A checkpoint whose model and trainer tensors depend on ``step`` and ``value``."""
    checkpoints.save(run_dir, step, {"w": torch.full((2, 3), step + value), "b": torch.arange(3.0)},
                     {"format": "test"}, {"optimizer.0.exp_avg": torch.full((2,), -step)},
                     {"lr": 0.1 * step}, "test-format")


def _trainer_files(run_dir) -> list[str]:
    return sorted(p.name for p in run_dir.glob("trainer-*.safetensors"))


def test_save_then_load_latest_round_trips(tmp_path):
    assert not checkpoints.exists(tmp_path)
    _save(tmp_path, 1)
    _save(tmp_path, 2)
    assert checkpoints.exists(tmp_path) and _trainer_files(tmp_path) == ["trainer-00000002.safetensors"]
    ckpt = checkpoints.load_latest(tmp_path)
    assert ckpt.step == 2 and ckpt.trainer_state == {"lr": 0.2}
    torch.testing.assert_close(ckpt.model_tensors["w"], torch.full((2, 3), 2.0))
    torch.testing.assert_close(ckpt.trainer_tensors["optimizer.0.exp_avg"], torch.full((2,), -2))
    digest = checkpoints.tensors_digest(ckpt.model_tensors)
    assert ckpt.model_meta == {"format": "test", "step": 2, "sha256": digest}
    assert json.loads((tmp_path / "model.json").read_text()) == ckpt.model_meta


def test_a_crash_after_the_trainer_write_resumes_from_the_previous_step(tmp_path, kill_checkpoint):
    _save(tmp_path, 1)
    kill_checkpoint(2, 1)  # step 2: trainer state written, the weights not
    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path, 2)
    assert len(_trainer_files(tmp_path)) == 2
    ckpt = checkpoints.load_latest(tmp_path)
    assert ckpt.step == 1 and ckpt.trainer_state == {"lr": 0.1}
    assert _trainer_files(tmp_path) == ["trainer-00000001.safetensors"]


def test_a_crash_after_the_weights_write_repairs_model_json(tmp_path, kill_checkpoint):
    _save(tmp_path, 1)
    kill_checkpoint(2, 2)  # step 2: trainer state and weights written, model.json not
    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path, 2)
    assert json.loads((tmp_path / "model.json").read_text())["step"] == 1
    ckpt = checkpoints.load_latest(tmp_path)
    assert ckpt.step == 2 and ckpt.trainer_state == {"lr": 0.2}
    on_disk = json.loads((tmp_path / "model.json").read_text())
    assert on_disk == ckpt.model_meta and on_disk["sha256"] == checkpoints.tensors_digest(ckpt.model_tensors)
    assert _trainer_files(tmp_path) == ["trainer-00000002.safetensors"]


def test_a_trainer_state_of_other_weights_is_refused(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _save(a, 1)
    _save(b, 1, value=0.5)
    shutil.copy(b / "model.safetensors", a / "model.safetensors")
    with pytest.raises(InputError, match="does not belong to model.safetensors.*new out folder or pass resume=False"):
        checkpoints.load_latest(a)
    (a / "trainer-00000001.safetensors").unlink()
    with pytest.raises(InputError, match=r"optimizer state.*start a new out folder \(resume=False starts"):
        checkpoints.load_latest(a)
    (a / "model.safetensors").unlink()
    with pytest.raises(InputError, match="no checkpoint to resume"):
        checkpoints.load_latest(a)


def test_tensors_digest_sees_every_value_and_ignores_dict_order():
    tensors = {"a": torch.arange(6.0).reshape(2, 3), "b": torch.ones(4, dtype=torch.int64)}
    digest = checkpoints.tensors_digest(tensors)
    assert checkpoints.tensors_digest(dict(reversed(tensors.items()))) == digest
    changed = {**tensors, "a": tensors["a"].clone()}
    changed["a"][1, 2] += 1e-3
    assert checkpoints.tensors_digest(changed) != digest
    assert checkpoints.tensors_digest({**tensors, "a": tensors["a"].double()}) != digest
    assert checkpoints.tensors_digest({**tensors, "a": tensors["a"].reshape(3, 2)}) != digest


def test_a_crash_during_the_first_checkpoint_leaves_nothing_to_resume_and_a_new_run_starts(tmp_path, kill_checkpoint):
    kill_checkpoint(1, 1)  # step 1: trainer state written, the weights not
    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path, 1)
    assert _trainer_files(tmp_path) == ["trainer-00000001.safetensors"] and not checkpoints.exists(tmp_path)
    with pytest.raises(InputError, match="run it again to start it afresh"):
        checkpoints.load_latest(tmp_path)
    _save(tmp_path, 2)
    assert checkpoints.load_latest(tmp_path).step == 2
    assert _trainer_files(tmp_path) == ["trainer-00000002.safetensors"]


def test_temporaries_of_writes_killed_midway_are_removed_on_the_next_write_and_resume(tmp_path):
    """A SIGKILL inside ``files.atomic_write`` leaves its hidden ``.tmp``; the next save or load removes the
    ones of this checkpoint's files (and nothing else)."""
    _save(tmp_path, 1)
    stale = [tmp_path / ".model.safetensors.k1.tmp", tmp_path / ".model.json.k2.tmp",
             tmp_path / ".trainer-00000002.safetensors.k3.tmp"]
    other = tmp_path / ".notes.txt.k4.tmp"
    for path in [*stale, other]:
        path.write_bytes(b"")
    checkpoints.load_latest(tmp_path)
    assert not any(p.exists() for p in stale) and other.exists()
    stale[0].write_bytes(b"")
    _save(tmp_path, 2)
    assert not stale[0].exists() and other.exists()
