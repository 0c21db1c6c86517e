import typing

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


def test_every_precision_choice_resolves_to_a_resolved_one(cpu_bf16):
    cpu = torch.device("cpu")
    assert typing.get_args(devices.Precision) == ("auto", "fp32", "bf16")
    for fast in (False, True):
        cpu_bf16(fast)
        assert {devices.resolve_precision(p, cpu) for p in typing.get_args(devices.Precision)} == \
            set(typing.get_args(devices.ResolvedPrecision))


def test_precision_autocast_is_bfloat16_for_bf16_and_fp32_for_fp32_also_inside_an_outer_autocast():
    cpu = torch.device("cpu")
    a, b = torch.randn(4, 8), torch.randn(8, 3)
    want = a @ b
    with devices.precision_autocast("bf16", cpu):
        assert (a @ b).dtype == torch.bfloat16
    with devices.precision_autocast("fp32", cpu):
        assert torch.equal(a @ b, want)
    with torch.autocast("cpu", dtype=torch.bfloat16), devices.precision_autocast("fp32", cpu):
        assert torch.equal(a @ b, want)
    with pytest.raises(ValueError, match="resolved precision"):
        devices.precision_autocast("auto", cpu)
