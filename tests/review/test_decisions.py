"""The decisions file: appended, read back, last decision wins, torn tails and bad lines."""

from __future__ import annotations

import json

import pytest

from bptdata.review import DecisionLog, DecisionsError, read_decisions

A, B = "a" * 64, "b" * 64


def test_append_read_last_wins_and_clear(tmp_path):
    p = tmp_path / "review.jsonl"
    log = DecisionLog(p)
    log.append(A, "x/a.obj", "reject", "scan")
    log.append(B, "x/b.obj", "reject")
    log.append(B, "x/b.obj", "keep")
    log.append(A, "x/a.obj", "clear")  # an undo back to no decision
    lines = [json.loads(s) for s in p.read_text().splitlines()]
    assert [d["decision"] for d in lines] == ["reject", "reject", "keep", "clear"]
    assert set(lines[0]) == {"file_sha256", "source", "decision", "note", "time"}
    assert read_decisions(p) == {B: ("keep", "")}
    assert DecisionLog(p).current()[B]["decision"] == "keep"  # a new server reads them back


def test_torn_last_line_is_cut_and_never_acted_on(tmp_path):
    p = tmp_path / "review.jsonl"
    DecisionLog(p).append(A, "a.obj", "keep")
    with open(p, "ab") as fh:
        fh.write(b'{"file_sha256": "' + B.encode() + b'", "decis')  # killed mid-write
    assert read_decisions(p) == {A: ("keep", "")}
    DecisionLog(p).append(B, "b.obj", "reject")  # the next line stands on its own
    assert read_decisions(p) == {A: ("keep", ""), B: ("reject", "")}


@pytest.mark.parametrize(
    "line, why",
    [
        ("not json", "line 2"),
        ('{"file_sha256": "abc", "decision": "keep"}', "64 lower-case hex"),
        ('{"file_sha256": "' + B + '", "decision": "maybe"}', "decision must be one of"),
        ("[1, 2]", "not a JSON object"),
    ],
)
def test_bad_line_names_file_and_line(tmp_path, line, why):
    p = tmp_path / "review.jsonl"
    DecisionLog(p).append(A, "a.obj", "keep")
    with open(p, "a") as fh:
        fh.write(line + "\n")
    with pytest.raises(DecisionsError, match=why) as exc:
        read_decisions(p)
    assert str(p) in str(exc.value) and "line 2" in str(exc.value)


def test_bad_decision_is_not_written(tmp_path):
    log = DecisionLog(tmp_path / "review.jsonl")
    with pytest.raises(ValueError):
        log.append("../../etc/passwd", "a.obj", "keep")
    assert not (tmp_path / "review.jsonl").exists()
