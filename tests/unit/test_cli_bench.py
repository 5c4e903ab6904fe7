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
        (["bench", "planner", "--planner-in", "process"], "--planner-in applies to 'bench stream' only"),
    ],
)
def test_a_bad_spin_option_is_a_usage_error(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "choice, cpus, placed",
    [("auto", 2, "thread"), ("auto", 4, "process"), ("auto", 8, "process"), ("thread", 8, "thread"), ("process", 1, "process")],
)
def test_the_planner_runs_in_a_process_only_with_cores_to_spare(choice: str, cpus: int, placed: str) -> None:
    from app.launch import planner_placement

    assert planner_placement(choice, cpus) == placed


def test_an_unknown_planner_placement_is_a_usage_error() -> None:
    from app.errors import UsageError
    from app.launch import planner_placement

    with pytest.raises(UsageError, match="auto, process or thread"):
        planner_placement("gpu", 8)
