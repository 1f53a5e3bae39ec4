"""Misuse of the Python module: every array layout numpy hands over
gives the C-ordered answer, the end of a stream reports the collision it
cut short, no call raises a PanicException or aborts the process, and the
thread count has the library's bound with 0 meaning every core.
"""
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import rlcnn

REPO = Path(__file__).resolve().parents[2]
WEIGHTS = REPO / "weights" / "rlcnn-case1.f16.safetensors"
SAMPLES = REPO / "weights" / "samples"


@pytest.fixture(scope="module")
def loc():
    return rlcnn.Localizer(str(WEIGHTS), backend="cpu", threads=1)


def windows(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 0.5, size=(n, 400, 6)).astype(np.float32)
    x[:, :, 2] += 9.81
    # Different axes, different scales: a transposed read cannot agree.
    x[:, :, 3:] *= 0.1
    return x


def stream(n, onset):
    """Quiet noise with a hit from `onset` for 100 samples, [n, 6] float32."""
    t = np.arange(n)
    s = np.zeros((n, 6), np.float32)
    s[:, 0] = ((t * 7919) % 13).astype(np.float32) * np.float32(0.01)
    s[onset:onset + 100, 0] += np.float32(3.0)
    s[:, 2] = np.float32(9.81)
    return s


def recording():
    return np.loadtxt(SAMPLES / "p01-t000.csv", delimiter=",", skiprows=1,
                      dtype=np.float32)[:, 1:]


def same_answers(got, want):
    assert np.array_equal(got["region"], want["region"])
    for key in ("p_upper", "leaf_probs", "p_region"):
        g = np.asarray(got[key], np.float32)
        w = np.asarray(want[key], np.float32)
        assert np.array_equal(g.view(np.uint32), w.view(np.uint32)), key


def layouts(x, tmp_path):
    """`x` (C-ordered float32) in every layout numpy can hand over."""
    fortran = np.asfortranarray(x)
    assert fortran.flags["F_CONTIGUOUS"] and not fortran.flags["C_CONTIGUOUS"]
    yield "fortran", fortran
    wide = np.zeros(x.shape[:-1] + (12,), np.float32)
    wide[..., ::2] = x
    yield "strided", wide[..., ::2]
    yield "reversed", x[::-1][::-1]
    yield "float64 fortran", np.asfortranarray(x.astype(np.float64))
    readonly = x.copy()
    readonly.flags.writeable = False
    yield "read-only", readonly
    mm = np.memmap(tmp_path / "x.bin", dtype=np.float32, mode="w+", shape=x.shape)
    mm[:] = x
    yield "memmap", mm
    yield "read-only memmap", np.memmap(tmp_path / "x.bin", dtype=np.float32, mode="r",
                                        shape=x.shape)
    yield "big-endian", x.astype(">f4")
    raw = np.zeros(x.nbytes + 1, np.uint8)
    unaligned = np.frombuffer(raw.data, dtype=np.float32, count=x.size, offset=1)
    unaligned = unaligned.reshape(x.shape)
    assert not unaligned.flags["ALIGNED"]
    unaligned[...] = x
    yield "unaligned", unaligned


def test_13_every_array_layout_gives_the_c_ordered_answer(loc, tmp_path):
    x = windows(4, 7)
    want = loc.localize(x)
    for name, array in layouts(x, tmp_path):
        got = loc.localize(array)
        try:
            same_answers(got, want)
        except AssertionError as e:
            raise AssertionError(f"{name}: {e}") from e
    # One window, [400, 6], Fortran-ordered, and a broadcast batch.
    same_answers(loc.localize(np.asfortranarray(x[1])), loc.localize(x[1]))
    broadcast = np.broadcast_to(x[2], (3, 400, 6))
    same_answers(loc.localize(broadcast), loc.localize(np.repeat(x[2:3], 3, axis=0)))


def test_13_the_monitor_reads_a_fortran_array_in_sample_order(loc):
    samples = recording()
    want = loc.monitor(inline=True)
    want_events = want.push(samples) + want.finish()
    assert len(want_events) == 1 and want_events[0].reason == ""
    for array in (np.asfortranarray(samples), np.asfortranarray(samples.astype(np.float64)),
                  samples[::-1][::-1]):
        got = loc.monitor(inline=True)
        events = got.push(array) + got.finish()
        assert [(e.onset_sample, e.region) for e in events] == \
            [(e.onset_sample, e.region) for e in want_events]


def test_14_a_collision_the_stream_cut_short_comes_out_of_finish(loc):
    for inline in (True, False):
        monitor = loc.monitor(inline=inline)
        assert monitor.push(stream(700, 560)) == []
        assert monitor.wait() == []
        events = monitor.finish()
        assert len(events) == 1, events
        e = events[0]
        # The hit starts at 560; the detector backtracks a sample or two.
        assert 557 <= e.onset_sample <= 560 and e.region is None and e.p_region is None
        assert "too close to the" in e.reason and "end" in e.reason, e.reason
        assert e.decision_latency_ms is None
        assert monitor.finish() == [], "reported once"
        with pytest.raises(ValueError, match="after finish"):
            monitor.push(stream(10, 0))


def test_15_bad_timeouts_raise_value_error_not_a_panic(loc):
    monitor = loc.monitor()
    monitor.push(stream(2000, 1500))
    for bad in (1e300, float("nan"), float("inf"), -1.0, 86400.5):
        for call in (monitor.wait, monitor.finish):
            with pytest.raises(ValueError, match="timeout_s"):
                call(bad)
    events = monitor.finish(86400.0)
    assert [e.onset_sample for e in events] == [1500]


def test_15_an_array_too_large_for_memory_raises_memory_error(loc):
    x = windows(1, 3)
    # Stands for 960 TB of float32: no machine's allocator gives that.
    huge = np.broadcast_to(x[0], (10**11, 400, 6))
    with pytest.raises(MemoryError):
        loc.localize(huge)
    with pytest.raises(MemoryError):
        loc.monitor().push(np.broadcast_to(x[0, 0], (10**14, 6)))
    # The localizer still works.
    assert loc.localize(x)["region"].shape == (1,)


def test_15_no_call_leaves_a_panic_exception(loc):
    # A PanicException is a BaseException: run the misusing calls in a child
    # process and check that each ends in an ordinary exception or a value.
    code = f"""
import numpy as np, rlcnn
loc = rlcnn.Localizer({str(WEIGHTS)!r}, backend="cpu", threads=1)
m = loc.monitor()
calls = [
    lambda: m.wait(1e300), lambda: m.wait(float("nan")), lambda: m.finish(-5),
    lambda: loc.localize(np.zeros((0, 400, 6), np.float32)),
    lambda: loc.localize(np.zeros((2, 400, 6, 1), np.float32)),
    lambda: loc.localize(np.zeros((400, 6), np.complex64)),
    lambda: loc.localize(np.float32(1.0)),
    lambda: m.push(np.zeros((0, 6), np.float32)),
    lambda: m.push(np.full((5, 6), np.nan, np.float32)),
    lambda: rlcnn.segment("/nonexistent.csv", sample_rate_hz=float("nan")),
    lambda: rlcnn.segment({str(SAMPLES / "p01-t000.csv")!r}, pre_trigger_samples=10**30),
]
for call in calls:
    try:
        call()
    except Exception:
        pass
print("done")
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "done", run.stderr
    assert "PanicException" not in run.stderr and "panicked" not in run.stderr


def test_16_threads_have_the_librarys_bound_and_zero_is_every_core():
    with pytest.raises(ValueError, match=r"threads must be from 1 to \d+"):
        rlcnn.Localizer(str(WEIGHTS), backend="cpu", threads=10**6)
    # Refused whichever backend was asked for.
    with pytest.raises(ValueError, match="threads must be"):
        rlcnn.Localizer(str(WEIGHTS), backend="gpu", threads=10**6)
    with pytest.raises(OverflowError):
        rlcnn.Localizer(str(WEIGHTS), backend="cpu", threads=-1)
    every_core = rlcnn.Localizer(str(WEIGHTS), backend="cpu").backend
    zero = rlcnn.Localizer(str(WEIGHTS), backend="cpu", threads=0).backend
    assert zero == every_core, (zero, every_core)
    reference = rlcnn.Localizer(str(WEIGHTS), backend="reference", threads=0).backend
    assert every_core.split(", ")[1] in reference, (reference, every_core)


# Empty, odd and out-of-range calls.

def test_empty_batches_and_pushes_give_empty_answers(loc):
    got = loc.localize(np.zeros((0, 400, 6), np.float32))
    assert got["region"].shape == (0,) and got["leaf_probs"].shape == (0, 4)
    assert got["reason"].shape == (0,)
    assert loc.monitor().push(np.zeros((0, 6), np.float32)) == []


def test_wrong_dtypes_and_shapes_name_what_was_expected(loc):
    for bad in (np.zeros((2, 400, 6), np.float16), np.zeros((2, 400, 6), np.complex64),
                np.zeros((2, 400, 6), bool), np.zeros((2, 400, 6), object)):
        with pytest.raises(ValueError, match=f"float32 or float64.*{bad.dtype}"):
            loc.localize(bad)
    for shape in ((2, 6, 400), (2, 400, 6, 1), (400,), (), (1, 1, 400, 6)):
        with pytest.raises(ValueError, match=r"\[N, 400, 6\]"):
            loc.localize(np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="got a float"):
        loc.localize(1.5)


def test_nan_and_infinite_values_reject_their_window_with_its_place(loc):
    x = windows(3, 11)
    x[0, 17, 4] = np.nan
    x[2, 399, 0] = -np.inf
    got = loc.localize(x)
    assert list(got["region"][[0, 2]]) == [-1, -1] and got["region"][1] >= 0
    assert "sample 17" in got["reason"][0] and "sample 399" in got["reason"][2]
    assert np.isnan(got["p_upper"][0]) and got["half"][0] == ""


def test_a_weights_path_that_is_a_folder_or_not_utf8(tmp_path):
    folder = tmp_path / "weights.safetensors"
    folder.mkdir()
    with pytest.raises(rlcnn.WeightsError, match="weights.safetensors"):
        rlcnn.Localizer(str(folder))
    odd = os.fsdecode(os.fsencode(str(tmp_path)) + b"/w\xff.safetensors")
    with open(os.fsencode(odd), "wb") as out:
        out.write(WEIGHTS.read_bytes())
    assert rlcnn.Localizer(odd, backend="cpu", threads=1).localize(windows(1, 1))["region"] >= 0
    assert rlcnn.read_weights_metadata(Path(odd))["architecture"] == "rl-cnn"


def test_python_threads_pushing_into_one_monitor_take_turns(loc):
    monitor = loc.monitor(inline=True)
    samples = stream(4000, 1500)
    errors = []

    def work(part):
        try:
            for start in range(0, len(part), 10):
                monitor.push(part[start:start + 10])
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(samples[i:i + 1000],))
               for i in range(0, 4000, 1000)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert monitor.samples_pushed == 4000
