"""``safe_nav_envs.tasks.brake_backups.select_brakes`` on its own (through the task: test_quadrotor_backups)."""

import pytest

from safe_nav_envs.tasks.brake_backups import BrakeBackup, select_brakes

_SHIPPED = (BrakeBackup("a", 4.0, 4.0, 0.2, 0.08), BrakeBackup("b", 3.0, 8.0, 0.4, 0.08))
_ROOM = (-0.9, 0.9, 0.1, 1.9)


def test_primary_all_and_names() -> None:
    assert select_brakes("primary", _SHIPPED, _ROOM) == _SHIPPED[:1]
    assert select_brakes("all", _SHIPPED, _ROOM) == _SHIPPED
    assert select_brakes(["a", _SHIPPED[1]], _SHIPPED, _ROOM) == _SHIPPED


@pytest.mark.parametrize(
    ("selection", "message"),
    [
        ("some", "must be 'primary', 'all'"),
        (["b"], "must start with the primary 'a'"),
        (["a", "a"], "repeated names"),
        (["a", "c"], "unknown profile 'c'"),
        (["a", BrakeBackup("c", 3.0, 8.0, 0.4, 0.95)], "leaves no room"),
        (["a", BrakeBackup("c", -1.0, 8.0, 0.4, 0.08)], "profile 'c': horizontal_gain"),
    ],
)
def test_bad_selections_name_the_problem(selection: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        select_brakes(selection, _SHIPPED, _ROOM)  # type: ignore[arg-type]
