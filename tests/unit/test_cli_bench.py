"""``depthpilot bench``: options are checked before anything runs."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bench", "planner", "--spin-ms", "2"], "--spin-ms applies to 'bench stream' only"),
        (["bench", "stream", "--spin-ms", "50"], "--spin-ms must be between 0 and 20 ms"),
        (["bench", "stream", "--spin-ms", "-1"], "--spin-ms must be between 0 and 20 ms"),
        (["bench", "stream", "--spin-ms", "nan"], "--spin-ms must be between 0 and 20 ms"),
    ],
)
def test_a_bad_spin_option_is_a_usage_error(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err
