"""RecordOutbox: records kept until cumulative receipts confirm them, resent when due."""

from __future__ import annotations

import threading

import pytest

from vehicle_agent.transport.outbox import RecordOutbox


def _filled(n: int, resend_after_s: float = 60.0) -> RecordOutbox:
    outbox = RecordOutbox(resend_after_s)
    for index in range(n):
        outbox.add(index, f"record {index}".encode())
    return outbox


def test_receipts_are_cumulative_and_never_go_back() -> None:
    outbox = _filled(5)
    outbox.confirm(3, done=False)
    assert outbox.unconfirmed == 2 and outbox.next_index == 5
    outbox.confirm(1, done=False)  # an older receipt overtaken by a newer one
    assert outbox.unconfirmed == 2
    assert outbox.due_for_resend(force=True) == [b"record 3", b"record 4"]


def test_nothing_is_resent_before_it_is_due() -> None:
    outbox = _filled(2)
    assert outbox.due_for_resend() == []
    outbox.request_resend()  # the collector came back
    assert outbox.due_for_resend() == [b"record 0", b"record 1"] and outbox.resent == 2
    assert outbox.due_for_resend() == []  # one request, one resend


def test_an_unanswered_record_is_resent_after_the_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    monkeypatch.setattr("vehicle_agent.transport.outbox.time.monotonic", lambda: clock[0])
    outbox = _filled(1, resend_after_s=2.0)
    clock[0] = 101.9
    assert outbox.due_for_resend() == []
    clock[0] = 102.1
    assert outbox.due_for_resend() == [b"record 0"]
    clock[0] = 103.0  # the resend restarted its wait
    assert outbox.due_for_resend() == []


def test_a_slow_collector_is_resent_to_ever_less_often_until_it_confirms(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [0.0]
    monkeypatch.setattr("vehicle_agent.transport.outbox.time.monotonic", lambda: clock[0])
    outbox = RecordOutbox(resend_after_s=2.0, max_resend_after_s=8.0)
    outbox.add(0, b"record 0")
    resent_at = []
    for tick in range(1, 400):  # 40 s of a collector that confirms nothing, polled every 0.1 s
        clock[0] = tick / 10
        if outbox.due_for_resend():
            resent_at.append(clock[0])
    gaps = [round(b - a, 1) for a, b in zip([0.0, *resent_at], resent_at, strict=False)]
    assert gaps[:4] == [2.1, 4.1, 8.1, 8.1]  # 2 s, doubled, capped at 8 s
    outbox.add(1, b"record 1")
    outbox.confirm(1, done=False)  # progress: the wait starts over at 2 s
    last = clock[0]
    while not outbox.due_for_resend():
        clock[0] += 0.1
    assert clock[0] - last == pytest.approx(2.05, abs=0.1)  # 2 s, not the 8 s it had grown to
    outbox.request_resend()  # a collector that came back is resent to at once, whatever the wait
    assert outbox.due_for_resend() == [b"record 1"]


def test_records_must_come_in_order_and_the_wait_must_be_positive() -> None:
    outbox = _filled(2)
    with pytest.raises(ValueError, match="record 3 added where record 2 is next"):
        outbox.add(3, b"x")
    with pytest.raises(ValueError, match="resend_after_s"):
        RecordOutbox(0.0)


def test_the_final_receipt_wakes_a_waiting_thread() -> None:
    outbox = _filled(1)
    assert not outbox.wait_done(0.01)
    waker = threading.Timer(0.05, outbox.confirm, args=(1, True))
    waker.start()
    assert outbox.wait_done(5.0) and outbox.unconfirmed == 0
    waker.join()
