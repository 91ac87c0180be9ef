"""The one CSV module (ilctrack.core.csvio): what is written reads back to the same doubles,
every logger dialect it accepts gives the numbers of the plain file, and everything else is
one line naming the file and the line. Bounded reads: devices, FIFOs and huge files are
refused without being read."""

import os
import re

import numpy as np
import pytest

from ilctrack.core import csvio


def _plain(columns, data):
    # written here with the standard library, not with csvio.format_table
    return "\n".join([",".join(columns), *(",".join(repr(float(v)) for v in r) for r in data)])


@pytest.fixture
def data():
    rng = np.random.default_rng(20261216)
    t = 0.001 * np.arange(1, 58)
    return np.column_stack([t, rng.normal(size=(57, 3)) * 10.0 ** rng.integers(-12, 12, (57, 3))])


def test_what_is_written_reads_back_bit_for_bit(data):
    text = csvio.format_table(["t", "a", "b", "c"], data, first_line="# a comment")
    assert text == "# a comment\n" + _plain(["t", "a", "b", "c"], data) + "\n"
    table = csvio.parse_table(text, source="f.csv")
    picked = csvio.select(table, ["t", "c", "a"])
    np.testing.assert_array_equal(picked.values, data[:, [0, 3, 1]])
    assert picked.ignored == ("b",)
    np.testing.assert_array_equal(picked.lines, np.arange(3, 3 + len(data)))


def test_the_hash_is_sha256_of_the_text():
    import hashlib

    assert csvio.digest("t,x\n0.1,2.0\n") == hashlib.sha256(b"t,x\n0.1,2.0\n").hexdigest()[:12]
    assert csvio.digest("t,x\n0.1,2.0\n") != csvio.digest("t,x\n0.1,2.00\n")


def _dialects(columns, data):
    """The same table as loggers write it; each with the column map it needs."""
    rows = [[repr(float(v)) for v in r] for r in data]
    logger = ["pos_" + c if c != "t" else "time" for c in columns]
    extra = lambda r: [*r, "on", "17"]  # noqa: E731
    return {
        "semicolon": (";".join(columns) + "\n" + "\n".join(";".join(r) for r in rows), {}),
        "tab, trailing tab": (
            "\t".join(columns) + "\t\n" + "\n".join("\t".join(r) + "\t" for r in rows),
            {},
        ),
        "comments and blank lines": (
            "# logger v2\n#\n"
            + ",".join(columns)
            + "\n"
            + "\n".join(
                ",".join(r) + ("\n\n# pause\n" if i == 3 else "") for i, r in enumerate(rows)
            ),
            {},
        ),
        "quoted header and cells": (
            ";".join(f'"{c}"' for c in columns)
            + "\n"
            + "\n".join(";".join(f'"{v}"' for v in r) for r in rows),
            {},
        ),
        "extra channels, renamed, in another order": (
            ";".join(extra(logger[::-1]))
            + "\n"
            + "\n".join(";".join(extra(r[::-1])) for r in rows),
            {c: l for c, l in zip(columns, logger, strict=True)},
        ),
        "units comment": ("# units: s,m,m,m\n" + _plain(columns, data), {}),
        "CRLF and a byte-order mark": ("\ufeff" + _plain(columns, data).replace("\n", "\r\n"), {}),
    }


@pytest.mark.parametrize("dialect", list(_dialects(["t", "a"], np.zeros((1, 2)))))
def test_every_logger_dialect_gives_the_plain_files_numbers(tmp_path, data, dialect):
    columns = ["t", "a", "b", "c"]
    text, mapping = _dialects(columns, data)[dialect]
    path = tmp_path / "logger.csv"
    path.write_bytes(text.encode("utf-8"))
    table = csvio.read_table(path)
    picked = csvio.select(table, columns, columns=mapping)
    np.testing.assert_array_equal(picked.values, data)


def test_a_units_row_is_read_when_declared_and_hinted_when_not():
    text = "t;x;y\ns;m;mm\n0.1;1;2\n0.2;3;4\n"
    table = csvio.parse_table(text, source="f.csv", units_row=True)
    picked = csvio.select(table, ["t", "y"])
    assert picked.units == ("s", "mm")
    np.testing.assert_array_equal(picked.values, [[0.1, 2], [0.2, 4]])
    with pytest.raises(
        csvio.CsvError,
        match=r"f.csv: line 2: not a number in column t: 's' "
        r"\(a units row\? mark it '# units: ...' or pass --units-row\)",
    ):
        csvio.select(csvio.parse_table(text, source="f.csv"), ["t", "x"])
    marked = csvio.parse_table("# units: s;m;mm\n" + text.replace("s;m;mm\n", ""), source="f")
    assert marked.units == ("s", "m", "mm") and marked.units_line == 1


@pytest.mark.parametrize(
    "text,message",
    [
        ("t,x;y\n0.1,1;2\n", "line 1: holds both ',' and ';': which one separates the columns?"),
        ("t,x,y\n0.1,1\n", "line 2: 2 values, expected 3 (truncated?)"),
        ("# c\nt,x,x\n0.1,1,2\n", "line 2: column x appears twice"),
        ("t,,y\n0.1,1,2\n", "line 1: column 2 has no name"),
        ("t;x\n0,1;0,2\n", "line 2: not a number in column t: '0,1' (a decimal comma?"),
        ("t,x\n0.1,1\n0.2,nan\n", "line 3: a value is not finite (NaN or inf) in column x"),
        ("t,x\n0.1,1\n0.2,1e999\n", "line 3: a value is not finite (NaN or inf) in column x"),
        ("t,x\n0.1,\n", "line 2: not a number in column x: 'an empty cell'"),
        ("# units: s\nt,x\n0.1,1\n", "line 1: 1 units for 2 columns"),
        ("t,pos\n0.1,1\n", "line 1: columns t,pos; expected t,x (missing x)"),
    ],
)
def test_what_is_not_a_table_is_one_line_with_the_line_number(text, message):
    with pytest.raises(csvio.CsvError) as caught:
        csvio.select(csvio.parse_table(text, source="m.csv"), ["t", "x"])
    line = str(caught.value)
    assert "\n" not in line and line.startswith("m.csv: ") and message in line, line


def test_extra_columns_need_not_be_numbers_and_a_bad_map_is_named():
    table = csvio.parse_table("t,x,status\n0.1,1,OK\n0.2,2,\n", source="m.csv")
    picked = csvio.select(table, ["t", "x"])
    assert picked.ignored == ("status",)
    with pytest.raises(csvio.CsvError, match=r"missing x \(mapped to pos_x\)"):
        csvio.select(table, ["t", "x"], columns={"x": "pos_x"})
    with pytest.raises(csvio.CsvError, match="the column map names z, not one of t, x"):
        csvio.select(table, ["t", "x"], columns={"z": "x"})
    assert csvio.parse_column_map("x=pos_x, y = pos_y") == {"x": "pos_x", "y": "pos_y"}
    for bad in ("x", "x=", "=a", "x=a,x=b", "x=a,y=a"):
        with pytest.raises(ValueError, match="--columns"):
            csvio.parse_column_map(bad)


def test_times_are_checked_and_resampled_against_an_independent_interpolation():
    t = np.array([0.0, 0.3, 0.7, 1.2])
    v = np.column_stack([t**2, -t])
    table = csvio.parse_table(_plain(["t", "a", "b"], np.column_stack([t, v])), source="r")
    onto = np.array([0.1, 0.5, 1.0])
    got = csvio.resample(table, t, v, onto)
    # by hand: the segment containing each time, and the straight line through its ends
    for i, s in enumerate(onto):
        k = np.searchsorted(t, s) - 1
        w = (s - t[k]) / (t[k + 1] - t[k])
        np.testing.assert_allclose(got[i], (1 - w) * v[k] + w * v[k + 1], rtol=1e-14)
    with pytest.raises(csvio.CsvError, match="r: covers t = 0 ... 1.2 s; resampling needs"):
        csvio.resample(table, t, v, np.array([0.5, 1.5]))
    with pytest.raises(csvio.CsvError, match="must increase"):
        csvio.resample(table, t[::-1], v, onto)
    huge = np.array([-1e308, 1e308])
    # np.interp alone gives 0 here (the slope over an infinite step), not 0.5
    with pytest.raises(csvio.CsvError, match="too far apart to interpolate"):
        csvio.resample(table, huge, np.array([[0.0], [1.0]]), np.array([0.0, 1.0]))
    with pytest.raises(csvio.CsvError, match=r"r: line 4: t = 0.7, expected 0.6"):
        csvio.check_times(table, t, np.arange(2, 6), np.array([0.0, 0.3, 0.6, 0.9]), hint="h")


def test_reads_are_bounded_devices_fifos_and_huge_files_refused(tmp_path):
    with pytest.raises(csvio.CsvError, match="/dev/zero: not a regular file"):
        csvio.read_text("/dev/zero")
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)  # nothing writes to it: a plain open would wait for ever
    with pytest.raises(csvio.CsvError, match="fifo.csv: not a regular file"):
        csvio.read_text(fifo)
    sparse = tmp_path / "huge.csv"
    with open(sparse, "wb") as f:
        f.truncate(2 * 2**30)  # 2 GB, no blocks on disk
    with pytest.raises(csvio.CsvError, match=re.escape("huge.csv: too large: 2 GB")):
        csvio.read_text(sparse)
    with pytest.raises(csvio.CsvError, match="is a directory"):
        csvio.read_text(tmp_path)
    with pytest.raises(csvio.CsvError, match="no such file"):
        csvio.read_text(tmp_path / "absent.csv")
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"t,x\n\x00\xff\xfe")
    with pytest.raises(csvio.CsvError, match="not UTF-8 text: line 2, column 2"):
        csvio.read_text(binary)
    small = tmp_path / "s.csv"
    small.write_text("t,x\n" * 100)
    with pytest.raises(csvio.CsvError, match="too large"):
        csvio.read_text(small, max_bytes=100)


def test_a_written_file_is_whole_or_absent(tmp_path, monkeypatch):
    target = tmp_path / "out.csv"
    target.write_text("old\n")

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError):
        csvio.write_atomic(target, "new\n")
    assert target.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "out.csv"
    ]
