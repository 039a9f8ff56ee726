"""tools.warmup: every listed kernel runs, and a failing one fails the warm-up."""

import pytest

from pam_hybrid_control.tools import warmup


def test_every_listed_kernel_runs(capsys: pytest.CaptureFixture[str]) -> None:
    names = [name for name, _ in warmup.kernel_calls()]
    assert len(names) == len(set(names))  # one entry per kernel and variant
    for module in ("arm.", "integrators.", "box_qp.", "problem.", "cost.", "cold_start.",
                   "ilqg."):
        assert any(name.startswith(module) for name in names), module
    assert warmup.main() == 0
    assert f"{len(names)}/{len(names)} kernels" in capsys.readouterr().out


def test_a_failing_kernel_fails_the_warmup(monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    def broken() -> None:
        raise TypeError("no matching signature")

    calls = [("arm.fine", lambda: None), ("arm.broken", broken)]
    monkeypatch.setattr(warmup, "kernel_calls", lambda: calls)
    assert warmup.main() == 1
    err = capsys.readouterr().err
    assert "arm.broken failed: TypeError: no matching signature" in err
    assert "FAILED: arm.broken" in err


def test_a_library_that_cannot_be_set_up_fails_the_warmup(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def unimportable() -> list:
        raise ImportError("pam_hybrid_control.model.arm")

    monkeypatch.setattr(warmup, "kernel_calls", unimportable)
    assert warmup.main() == 1
