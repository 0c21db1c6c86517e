import pytest
import torch

from vertiadaptor import devices
from vertiadaptor.errors import InputError


def test_auto_precision_is_bf16_exactly_where_the_cpu_multiplies_bf16_in_hardware(monkeypatch):
    cpu = torch.device("cpu")
    for amx, avx512_bf16, expected in ((True, False, "bf16"), (False, True, "bf16"), (False, False, "fp32")):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
        assert devices.resolve_precision("auto", cpu) == expected
        assert devices.resolve_precision("fp32", cpu) == "fp32" and devices.resolve_precision("bf16", cpu) == "bf16"


def test_an_unknown_precision_is_one_clear_error():
    with pytest.raises(InputError, match="precision 'fp16'"):
        devices.resolve_precision("fp16", torch.device("cpu"))


def test_emulated_bf16_has_a_one_line_reason_and_fast_bf16_none(monkeypatch):
    cpu = torch.device("cpu")
    for amx, avx512_bf16 in ((True, False), (False, True), (False, False)):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16, raising=False)
        reason = devices.emulated_bf16_reason(cpu)
        if amx or avx512_bf16:
            assert reason is None and devices.describe_machine(cpu)["fast_bf16"]
        else:
            assert "\n" not in reason and "emulated" in reason and devices.cpu_model() in reason
            assert not devices.describe_machine(cpu)["fast_bf16"]
