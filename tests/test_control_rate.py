"""The once-per-policy warning when a paced control loop runs at another rate than the training data."""

from __future__ import annotations

import logging

from lerobot_vpwem.policies.vpwem.control_rate import ControlRateCheck

from helpers import frame, tiny_policy


class ScriptedClock:
    """Frame i starts at ``interval(i)`` after frame i-1 and the policy spends ``busy(i)`` on it."""

    def __init__(self, interval, busy):
        self.interval, self.busy = interval, busy
        self.frame, self.start, self.in_call = 0, 0.0, False

    def __call__(self) -> float:
        if not self.in_call:  # a frame's start
            self.in_call = True
            self.start += self.interval(self.frame)
            return self.start
        self.in_call = False  # its end
        self.frame += 1
        return self.start + self.busy(self.frame - 1)


def decision_every_4(i: int) -> float:
    return 0.030 if i % 4 == 0 else 0.001  # a chunk denoised every 4th frame, the queue popped otherwise


def run(check: ControlRateCheck, frames: int) -> None:
    for _ in range(frames):
        with check.frame():
            with check.frame():  # a nested call (select_action -> predict_action_chunk) counts once
                pass


def warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_a_paced_loop_at_another_rate_warns_once(caplog):
    check = ControlRateCheck(fps=30, clock=ScriptedClock(lambda i: 0.1, decision_every_4))
    run(check, 100)
    (message,) = warnings(caplog)
    assert "10.0 Hz" in message and "trained on 30 fps" in message and "--fps=30" in message


def test_a_paced_loop_at_the_training_rate_is_quiet(caplog):
    run(ControlRateCheck(fps=10, clock=ScriptedClock(lambda i: 0.1, decision_every_4)), 100)
    assert not warnings(caplog)


def test_an_unpaced_loop_is_not_judged_by_its_wall_clock_rate(caplog):
    # lerobot-eval: the next frame comes as soon as the env has stepped (2 ms) after the policy returned.
    clock = ScriptedClock(lambda i: 0.002 + decision_every_4(i - 1) if i else 0.0, decision_every_4)
    run(ControlRateCheck(fps=30, clock=clock), 100)
    assert not warnings(caplog)


def test_a_slow_call_that_starts_no_interval_does_not_make_an_unpaced_loop_look_paced(caplog):
    # a decision every frame (n_action_steps=1) on a loaded machine: steady 0.28 s calls, and a slow one on the
    # last frame of each 17-frame window, which no interval of that window contains
    def busy(i: int) -> float:
        return 1.0 if i % 17 == 16 else 0.28

    clock = ScriptedClock(lambda i: 0.002 + busy(i - 1) if i else 0.0, busy)
    run(ControlRateCheck(fps=30, clock=clock), 100)
    assert not warnings(caplog)


def test_nothing_is_judged_without_a_training_fps_or_across_a_reset(caplog):
    run(ControlRateCheck(fps=None, clock=ScriptedClock(lambda i: 0.1, decision_every_4)), 100)
    check = ControlRateCheck(fps=30, clock=ScriptedClock(lambda i: 0.1, decision_every_4))
    for _ in range(10):
        run(check, 8)
        check.reset()  # episodes of 8 frames never fill a 16-frame window
    assert not warnings(caplog)


def test_the_policy_times_one_frame_per_select_action(caplog):
    policy = tiny_policy(n_action_steps=4).eval()
    policy.control_rate = ControlRateCheck(fps=30, clock=ScriptedClock(lambda i: 0.1, decision_every_4))
    for _ in range(17):  # 16 intervals
        policy.select_action(frame())
    assert len(warnings(caplog)) == 1
