"""ThrowClient.throw: which planner refusals right after a reset are asked again (races)
and which are the answer (verdicts). The services are scripted; the logic is the tool's."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from pam_hybrid_control.tools.client import START_ATTEMPTS, ThrowClient, ThrowRefused

NOT_HEARD = ("no fresh measurement of the arm (joint_states, pam/pressure) for inf s "
             "(allowed 0.2 s): is the plant running?")
OFF_START = "arm is not at the start state (theta off by +0.02, allowed 0.01); call reset"
ACCEPTED = (True, json.dumps({"throw_id": "t1", "start_time": 1.0}))


class ScriptedClient(ThrowClient):
    """A ThrowClient whose reset and plan_throw answers are scripted (no ROS)."""

    def __init__(self, answers: list[tuple[bool, str]]) -> None:
        self.answers, self.resets, self.events = list(answers), 0, {}
        self.plan_throw, self._planning = "plan_throw", False
        self.node = SimpleNamespace(get_logger=lambda: SimpleNamespace(info=lambda _: None))

    def reset_arm(self, timeout: float = 30.0) -> None:
        self.resets += 1

    def trigger(self, client, timeout: float) -> tuple[bool, str]:
        return self.answers.pop(0)

    def wait_for_summary(self, throw_id: str, timeout: float) -> dict:
        return {"throw_id": throw_id}


@pytest.mark.parametrize("race", [NOT_HEARD, OFF_START])
def test_a_race_right_after_the_reset_is_asked_again(race: str) -> None:
    client = ScriptedClient([(False, race), ACCEPTED])
    assert client.throw(None, 10.0).plan["throw_id"] == "t1"
    assert client.resets == 2


def test_a_race_that_persists_is_the_answer_after_the_last_attempt() -> None:
    client = ScriptedClient([(False, NOT_HEARD)] * START_ATTEMPTS)
    with pytest.raises(ThrowRefused, match="is the plant running"):
        client.throw(None, 10.0)
    assert client.resets == START_ATTEMPTS


def test_a_verdict_on_the_plan_is_the_answer_at_once() -> None:
    verdict = json.dumps({"error": "the plan misses the via angle by 0.08 rad"})
    client = ScriptedClient([(False, verdict), ACCEPTED])
    with pytest.raises(ThrowRefused) as refused:
        client.throw(None, 10.0)
    assert refused.value.answer["error"].startswith("the plan misses")
    assert client.resets == 1
