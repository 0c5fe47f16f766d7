"""The Hall angle sensors: the encoder hub's frame (golden bytes, every truncation, bit flips,
garbage, sequence gaps), its reader over a real pty against the hub emulator (rate, unplug and
replug, a frozen sensor, garbage and CRC errors on the wire), the AS5048A daisy chain on SPI at
the register level (command words, the pipeline, parity on every word, the error flag and its
clearing, diagnostics, stuck MISO), and the sensor model (quantisation, noise, harmonics)."""

from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pytest
from helpers import wait_for
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.estimator.as5048 import (
    ANGLE,
    CLEAR_ERROR_FLAG,
    DIAG_AGC,
    ERR_FRAMING,
    ERR_PARITY,
    MAGNITUDE,
    NOP,
    ChainReader,
    SpiError,
    bytes_to_words,
    even_parity_ok,
    open_spidev,
    read_command,
)
from nodes.estimator.hall_hub import (
    RAD_PER_COUNT,
    EncoderParamError,
    FrozenDetector,
    HubDecoder,
    HubFrame,
    HubOpenError,
    HubProtocolError,
    HubReader,
    HubReaderParams,
    HubReading,
    SensorStatus,
    crc16_ccitt_false,
    encode_frame,
    frame_bytes,
)
from nodes.sim.encoders import As5048Chain, EncoderModel, EncoderModelParams, HubEmulator

N = 12
LSB = 2 * math.pi / 16384


def crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE the slow way, straight from its definition (poly 0x1021, init 0xFFFF,
    MSB first, no reflection, no final XOR): the reference the fast one is checked against."""
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c


# A frame written out by hand from the spec: seq 0x1234, t_hub_us 0x89ABCDEF, 12 sensors.
GOLDEN_ANGLES = (0, 1, 0x3FFF, 0x2000, 0x1234, 0x0ABC, 100, 8191, 16000, 0x00FF, 0x0100, 0x3A5A)
GOLDEN_STATUS = (0, 0, 0, 0, 0x01, 0, 0, 0x08, 0, 0, 0x10, 0)
GOLDEN = bytes.fromhex(
    "a5 5a"                    # sync
    "01 0c"                    # version 1, n = 12
    "34 12"                    # seq 0x1234
    "ef cd ab 89"              # t_hub_us 0x89ABCDEF
    "00 00 00" "01 00 00" "ff 3f 00" "00 20 00"       # sensors 0-3: angle LE, status
    "34 12 01" "bc 0a 00" "64 00 00" "ff 1f 08"       # 4: MAG_WEAK, 7: LINK_ERROR
    "80 3e 00" "ff 00 00" "00 01 10" "5a 3a 00"       # 10: MISSING
    "0b 10")                   # CRC 0x100B, little endian


def golden_frame() -> HubFrame:
    return HubFrame(0x1234, 0x89ABCDEF, GOLDEN_ANGLES, GOLDEN_STATUS)


def frames(k: int, n: int = N, seq0: int = 0) -> list[bytes]:
    return [encode_frame((seq0 + j) & 0xFFFF, 2000 * j, [(37 * j + 5 * i) % 16384 for i in range(n)])
            for j in range(k)]


# --- the frame -----------------------------------------------------------------------------------

def test_the_crc_is_ccitt_false():
    assert crc16_ccitt_false(b"123456789") == 0x29B1 == crc_bitwise(b"123456789")
    assert crc_bitwise(GOLDEN[2:-2]) == 0x100B


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=120))
def test_the_fast_crc_is_the_bitwise_one(data):
    assert crc16_ccitt_false(data) == crc_bitwise(data)


def test_the_golden_frame_encodes_and_decodes():
    assert frame_bytes(12) == len(GOLDEN) == 48
    assert encode_frame(0x1234, 0x89ABCDEF, GOLDEN_ANGLES, GOLDEN_STATUS) == GOLDEN
    dec = HubDecoder()
    (fr,) = dec.feed(GOLDEN)
    assert fr == golden_frame()
    assert SensorStatus(fr.status[4]) is SensorStatus.MAG_WEAK
    assert fr.angles_rad()[2] == pytest.approx(0x3FFF * RAD_PER_COUNT)
    assert (dec.frames, dec.crc_errors, dec.resyncs, dec.partial_bytes) == (1, 0, 0, 0)


def test_the_bandwidth_figures_of_the_docstring():
    size = frame_bytes(12)
    assert (size * 500, size * 1000) == (24_000, 48_000)
    assert size * 500 / (115200 / 10) > 2.0                 # 115200 8N1 cannot carry 500 Hz
    assert size * 500 / (921600 / 10) == pytest.approx(0.26, abs=0.005)
    assert size * 1000 / (921600 / 10) == pytest.approx(0.52, abs=0.005)
    assert size <= 64                                       # one USB full-speed bulk packet


def test_encoding_rejects_what_the_wire_cannot_carry():
    with pytest.raises(HubProtocolError, match="0-16383"):
        encode_frame(0, 0, [16384] + [0] * 11)
    with pytest.raises(HubProtocolError, match="reserved"):
        encode_frame(0, 0, [0] * 12, [0x20] + [0] * 11)
    with pytest.raises(HubProtocolError, match="seq"):
        encode_frame(65536, 0, [0] * 12)
    with pytest.raises(HubProtocolError, match="1-32 sensors"):
        encode_frame(0, 0, [])


def test_every_truncation_waits_for_the_rest():
    """Cut anywhere, the first part gives nothing and the rest gives the frame, with nothing
    counted as skipped; byte by byte gives the same frames."""
    for k in range(len(GOLDEN)):
        dec = HubDecoder()
        assert dec.feed(GOLDEN[:k]) == [], k
        assert dec.feed(GOLDEN[k:]) == [golden_frame()], k
        assert (dec.resyncs, dec.crc_errors, dec.partial_bytes) == (0, 0, 0), k
    stream = b"".join(frames(3)) + GOLDEN
    dec = HubDecoder()
    got = [f for b in stream for f in dec.feed(bytes([b]))]
    assert [f.seq for f in got] == [0, 1, 2, 0x1234] and dec.resyncs == 0


def test_every_single_byte_error_in_the_golden_frame_is_caught():
    """All 48 x 255 one-byte corruptions: none is passed on, and the next frame comes out at
    once (a corrupted n is no 12-sensor header, so it holds nothing back)."""
    nxt = encode_frame(0x1235, 0x89ABCDEF + 2000, GOLDEN_ANGLES, GOLDEN_STATUS)
    for pos in range(len(GOLDEN)):
        for x in range(1, 256):
            bad = bytearray(GOLDEN)
            bad[pos] ^= x
            dec = HubDecoder()
            got = dec.feed(bytes(bad) + nxt)
            assert [f.seq for f in got] == [0x1235], (pos, x)


@settings(max_examples=300, deadline=None)
@given(seq=st.integers(0, 0xFFFF), t_us=st.integers(0, 0xFFFFFFFF),
       counts=st.lists(st.integers(0, 16383), min_size=N, max_size=N),
       flips=st.lists(st.tuples(st.integers(0, 47), st.integers(0, 7)), min_size=1, max_size=3, unique=True))
def test_a_frame_with_flipped_bits_is_never_passed_on(seq, t_us, counts, flips):
    """1-3 flipped bits anywhere but the n byte: CRC-16/CCITT-FALSE detects every 1-3 bit error
    in a 48-byte frame (odd counts by its x+1 factor, pairs within 32767 bits); flips in the
    sync or version make it no frame at all. The n byte is covered exhaustively above."""
    good = encode_frame(seq, t_us, counts)
    bad = bytearray(good)
    for pos, bit in flips:
        bad[pos if pos != 3 else 47] ^= 1 << bit
    if bytes(bad) == good:                     # two flips of the same bit of byte 47 cancel
        return
    dec = HubDecoder()
    assert dec.feed(bytes(bad)) == []
    after = dec.feed(frames(1, seq0=(seq + 1) & 0xFFFF)[0])
    assert len(after) == 1 and after[0].seq == (seq + 1) & 0xFFFF


def test_garbage_between_frames_is_skipped_and_counted():
    f = frames(4)
    fake_header = b"\xa5\x5a\x01\x0c" + bytes(20)          # a sync and header, then no valid frame
    junk = [b"\x00\xff\xa5", fake_header, b"\xa5\xa5\x5a\x02\x0c"]
    stream = f[0] + junk[0] + f[1] + junk[1] + f[2] + junk[2] + f[3]
    dec = HubDecoder()
    got = dec.feed(stream)
    assert [fr.seq for fr in got] == [0, 1, 2, 3]
    assert dec.resyncs == sum(map(len, junk))
    assert dec.bad_headers == 1                           # version 2 after the last sync
    assert dec.crc_errors == 1                            # the fake header's frame
    assert dec.gaps == 0


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=60), min_size=4, max_size=4), st.integers(1, 17))
def test_random_garbage_between_frames_resynchronises(junk, chunk):
    f = frames(5)
    stream = f[0] + b"".join(j + fr for j, fr in zip(junk, f[1:], strict=True))
    dec = HubDecoder()
    got = [fr for k in range(0, len(stream), chunk) for fr in dec.feed(stream[k:k + chunk])]
    assert [fr.seq for fr in got] == [0, 1, 2, 3, 4]
    assert dec.resyncs == sum(map(len, junk))


def test_sequence_gaps_duplicates_and_wrap_are_counted():
    def fr(seq):
        return encode_frame(seq, 0, [0] * N)
    dec = HubDecoder()
    got = dec.feed(b"".join(fr(s) for s in (0, 1, 2, 5, 6, 6, 7, 65534, 65535, 0, 1)))
    assert [f.seq for f in got] == [0, 1, 2, 5, 6, 7, 65534, 65535, 0, 1]
    assert dec.gaps == 2 and dec.missing == 2 + (65534 - 7 - 1)
    assert dec.duplicates == 1
    dec.reset()                                           # a reopen: a new stream, no gap
    assert len(dec.feed(fr(40000))) == 1 and dec.gaps == 2


def test_a_good_crc_over_bad_fields_or_another_n_is_dropped():
    body = bytearray(GOLDEN[2:-2])
    body[8:10] = (0xFFFF).to_bytes(2, "little")           # sensor 0's angle with bits 15..14 set
    bad = b"\xa5\x5a" + bytes(body) + crc16_ccitt_false(body).to_bytes(2, "little")
    dec = HubDecoder()
    assert dec.feed(bad + encode_frame(7, 0, [0] * 4)) == []
    assert dec.bad_fields == 1 and dec.wrong_n == 1 and dec.crc_errors == 0
    assert len(HubDecoder(n_sensors=None).feed(encode_frame(7, 0, [0] * 4))) == 1


# --- stuck sensors -------------------------------------------------------------------------------

def test_the_frozen_detector_fires_at_its_bound_and_not_before():
    det = FrozenDetector(2, frozen_after_s=0.1, min_frames=50)
    t = 0.0
    first = None
    for k in range(200):                                  # 500 Hz; sensor 1 changes every frame
        fz = det.update([1234, k % 16384], t)
        if fz[0] and first is None:
            first = k
        assert not fz[1]
        t += 0.002
    assert first == 50                                    # t = 0.100 s, the 51st equal reading
    assert det.events == 1
    assert not det.update([1235, 0], t)[0]                # it moves: valid again
    # a status error resets the run; it is not "frozen" while invalid
    det.reset()
    for k in range(100):
        assert not det.update([5, 5], k * 0.002, valid=[k % 30 != 29, True])[0]


def test_a_still_sensor_with_data_sheet_noise_never_looks_frozen():
    model = EncoderModel(EncoderModelParams(seed=3))
    det = FrozenDetector(N)
    q = np.zeros(N)
    for k in range(5000):                                 # 10 s at rest at 500 Hz
        assert not det.update(model.measure_counts(q), k * 0.002).any()


# --- the reader over a pty -----------------------------------------------------------------------

class Collect:
    """Readings and state changes from the reader thread."""

    def __init__(self) -> None:
        self.readings: list[HubReading] = []
        self.states: list[tuple[str, float]] = []
        self.lock = threading.Lock()

    def reading(self, r: HubReading) -> None:
        with self.lock:
            self.readings.append(r)

    def state(self, s: str, reason: str) -> None:
        with self.lock:
            self.states.append((s, time.monotonic()))

    def count(self) -> int:
        with self.lock:
            return len(self.readings)

    def snapshot(self) -> list[HubReading]:
        with self.lock:
            return list(self.readings)


def rest_angles():
    q = np.linspace(-0.5, 0.5, N)
    return lambda: q


def test_the_reader_gets_the_hub_frames_at_the_rate():
    model = EncoderModel(EncoderModelParams(seed=1))
    c = Collect()
    with HubEmulator(rest_angles(), model, rate_hz=500.0) as emu, \
            HubReader(HubReaderParams(port=emu.port, newest_only=False), on_reading=c.reading,
                      on_state=c.state) as rd:
        wait_for(lambda: c.count() >= 300, timeout_s=10.0, what="300 frames")
        got = c.snapshot()
        st_ = rd.stats()
        overruns = emu.stats().overruns
        assert rd.state == "up"
    seqs = [r.frame.seq for r in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))        # every frame (newest_only off)
    # Each frame is one period later on the hub's clock; the one exception is the emulator
    # starved by a loaded machine (it counts an overrun and skips ahead rather than bursting).
    dt_us = np.diff([r.frame.t_hub_us for r in got])
    off = dt_us[~np.isin(dt_us, (1999, 2000, 2001))]
    assert len(off) <= overruns and all(off > 5 * 2000), (dt_us, overruns)
    # the reader keeps pace with the hub's clock (500 Hz, above): what arrives in a wall-clock
    # span is what the hub sent in it. Not frames per wall second: a starved emulator sends
    # fewer (it read 371 Hz once in CI), and that is the machine, not the reader.
    span_s = (got[-1].t_rx_mono_ns - got[0].t_rx_mono_ns) * 1e-9
    span_hub_s = (got[-1].frame.t_hub_us - got[0].frame.t_hub_us) * 1e-6
    assert span_s == pytest.approx(span_hub_s, rel=0.2), (span_s, span_hub_s, overruns)
    assert st_.crc_errors == 0 and st_.gaps == 0 and st_.resyncs == 0 and st_.opens == 1
    assert all(all(r.valid) for r in got)
    # the raw counts are the joint angles through the mounting (1 deg: harmonics + noise)
    q = model.joint_rad(np.array(got[-1].frame.raw_counts))
    assert q == pytest.approx(rest_angles()(), abs=math.radians(1.0))
    assert [s for s, _ in c.states] == ["connecting", "up"]


def test_unplug_is_seen_at_once_and_replug_brings_frames_back():
    c = Collect()
    with HubEmulator(rest_angles(), EncoderModel(), rate_hz=500.0) as emu, \
            HubReader(HubReaderParams(port=emu.port, reopen_min_s=0.02, reopen_max_s=0.1),
                      on_reading=c.reading, on_state=c.state) as rd:
        wait_for(lambda: rd.state == "up", what="link up")
        t_unplug = time.monotonic()
        emu.unplug()
        # the callback's record, not rd.state: the state is set before on_state is called
        wait_for(lambda: any(s == "down" for s, _ in list(c.states)), timeout_s=2.0, what="link down")
        t_down = next(t for s, t in c.states if s == "down")
        assert t_down - t_unplug < 0.25                   # a hangup wakes the reader at once
        assert "reopening" in rd.last_error
        n_before = c.count()
        wait_for(lambda: rd.stats().open_failures >= 2, what="reopen attempts")   # with backoff
        assert rd.state == "down" and c.count() == n_before and "no such device" in rd.last_error
        t_replug_ns = time.monotonic_ns()
        emu.replug()
        wait_for(lambda: c.count() > n_before + 50, timeout_s=5.0, what="frames after replug")
        assert rd.state == "up"
        st_ = rd.stats()
    assert st_.opens == 2 and st_.gaps == 0              # a new stream after the reopen
    assert [s for s, _ in c.states] == ["connecting", "up", "down", "connecting", "up"]
    after = c.snapshot()[n_before:]
    # Back within the longest reopen delay (0.1 s) plus scheduling; frames the restarted hub
    # (seq from 0) sent before the reopen were stale and flushed.
    assert (after[0].t_rx_mono_ns - t_replug_ns) * 1e-9 < 0.1 + 0.25
    assert after[0].frame.seq < (0.1 + 0.25) * 500


def test_a_frozen_sensor_is_invalid_within_the_bound_and_not_before():
    c = Collect()
    with HubEmulator(rest_angles(), EncoderModel(EncoderModelParams(seed=2)), rate_hz=500.0) as emu, \
            HubReader(HubReaderParams(port=emu.port, newest_only=False), on_reading=c.reading) as rd:
        wait_for(lambda: c.count() >= 100, timeout_s=10.0, what="100 frames")
        t_freeze_ns = time.monotonic_ns()
        emu.freeze(3)
        wait_for(lambda: any(r.frozen[3] for r in c.snapshot()), timeout_s=5.0, what="sensor 3 frozen")
        got = c.snapshot()
        emu.freeze(3, False)
        n_now = len(got)
        wait_for(lambda: c.count() > n_now + 5 and c.snapshot()[-1].valid[3], what="valid again")
        assert rd.stats().frozen_events == 1
    m = next(k for k, r in enumerate(got) if r.frozen[3])
    v = got[m].frame.raw_counts[3]
    r0 = m
    while got[r0 - 1].frame.raw_counts[3] == v:
        r0 -= 1
    t = [r.frame.t_hub_us for r in got]
    assert t[m] - t[r0] >= 100_000 and m - r0 + 1 >= 50          # not before the bound ...
    assert t[m - 1] - t[r0] < 100_000 or m - r0 < 50             # ... and at the first frame past it
    assert got[m].t_rx_mono_ns - t_freeze_ns < 0.1e9 + 0.3e9     # within 0.1 s (+ scheduling)
    assert not any(r.frozen[3] for r in got[:m])
    assert not any(any(r.frozen[:3] + r.frozen[4:]) for r in got)
    assert not any(r.valid[3] for r in got[m:])
    assert np.isnan(got[m].angles_rad()[3]) and not np.isnan(got[m].angles_rad()[2])


def test_garbage_and_a_bad_crc_on_the_wire_are_skipped():
    c = Collect()
    with HubEmulator(rest_angles(), EncoderModel(), rate_hz=500.0) as emu, \
            HubReader(emu.port, on_reading=c.reading) as rd:
        wait_for(lambda: c.count() >= 20, what="20 frames")
        junk = b"\x5a\xa5\xa5\x5a\x01\x0c junk"          # with a sync and a 12-sensor header
        emu.inject_garbage(junk)
        emu.corrupt_next_crc()
        emu.set_status(7, SensorStatus.MISSING)
        wait_for(lambda: rd.stats().crc_errors >= 1 and c.count() >= 60, what="more frames")
        st_ = rd.stats()
        last = c.snapshot()[-1]
    assert st_.crc_errors == 2                                    # the fake header, the bad frame
    assert st_.resyncs == len(junk) + frame_bytes(12)
    assert st_.gaps == 1 and st_.missing == 1                     # the frame with the bad CRC
    assert last.frame.status[7] == SensorStatus.MISSING and not last.valid[7] and last.valid[6]


def test_the_latest_only_slot_keeps_the_newest():
    with HubEmulator(rest_angles(), EncoderModel(), rate_hz=500.0) as emu, HubReader(emu.port) as rd:
        first = wait_for(rd.take, what="a reading")
        wait_for(lambda: rd.stats().frames > first.frame.seq + 10, what="more frames")
        r = rd.take()
        assert r is not None and r.frame.seq > first.frame.seq
        assert rd.stats().dropped >= 5


def test_a_missing_device_says_what_to_do(tmp_path):
    with pytest.raises(HubOpenError, match="plugged in"):
        HubReader(str(tmp_path / "ttyACM9")).start()
    rd = HubReader(HubReaderParams(port=f"serial://{tmp_path / 'ttyACM9'}", wait_for_device=True,
                                   reopen_min_s=0.01, reopen_max_s=0.02)).start()
    try:
        assert rd.state == "down" and "no such device" in rd.last_error
        wait_for(lambda: rd.stats().open_failures >= 3, what="retries")
        assert rd.stats().opens == 0 and rd.state == "down"
    finally:
        rd.close()


# --- the AS5048A chain on SPI --------------------------------------------------------------------

def quiet_model(n: int = N, **kw) -> EncoderModel:
    """No noise, no eccentricity, no offset: counts = round(q / LSB)."""
    return EncoderModel(EncoderModelParams(n_sensors=n, noise_rms_rad=0.0, harmonic1_rad=0.0,
                                           harmonic2_rad=0.0, offsets_rad=(0.0,) * n, **kw))


class Angles:
    def __init__(self, q):
        self.q = np.asarray(q, dtype=float)

    def __call__(self):
        return self.q


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 1_000_000_000

    def __call__(self) -> int:
        self.t_ns += 1000           # every read of the clock: 1 us later
        return self.t_ns

    def advance(self, dt_s: float) -> None:
        self.t_ns += int(dt_s * 1e9)


def test_command_words_are_the_data_sheets():
    assert read_command(ANGLE) == 0xFFFF
    assert read_command(MAGNITUDE) == 0x7FFE
    assert read_command(DIAG_AGC) == 0x7FFD
    assert read_command(CLEAR_ERROR_FLAG) == 0x4001
    assert read_command(NOP) == 0xC000
    for w in range(0, 0x10000, 7):
        assert even_parity_ok(w) == (bin(w).count("1") % 2 == 0)


def test_the_pipeline_answers_the_previous_command():
    """The first read has nothing to answer; each later one returns the angles the chips
    latched at the end of the previous read's transfer, stamped with that time."""
    q = Angles(np.full(N, 0.1))
    chain = As5048Chain(q, quiet_model())
    clock = FakeClock()
    rd = ChainReader(chain, N, clock_ns=clock)
    s1 = rd.read_angles()
    t1 = rd._t_last_ns
    assert not s1.valid.any() and (s1.raw_counts == -1).all()
    q.q = np.full(N, 0.2)
    s2 = rd.read_angles()
    assert s2.valid.all()
    assert (s2.raw_counts == round(0.1 / LSB)).all()            # latched during read 1
    assert s2.t_sample_mono_ns == t1
    s3 = rd.read_angles()
    assert (s3.raw_counts == round(0.2 / LSB)).all()
    assert rd.parity_errors == 0 and rd.error_flags == 0 and chain.errors == {}


def test_sensors_are_numbered_along_the_chain():
    """A literal shift register in the emulator, so the reader's word order is tested: each
    sensor gets its own angle back, not its neighbour's."""
    q = np.linspace(0.05, 1.2, N)
    chain = As5048Chain(Angles(q), quiet_model())
    rd = ChainReader(chain, N)
    rd.read_angles()
    s = rd.read_angles()
    assert list(s.raw_counts) == [round(x / LSB) for x in q]


def test_parity_is_checked_on_every_word():
    chain = As5048Chain(Angles(np.full(N, 0.3)), quiet_model())
    sent: list[list[int]] = []
    real = chain.xfer2
    chain.xfer2 = lambda data: (sent.append(list(data)), real(data))[1]
    rd = ChainReader(chain, N)
    rd.read_angles()
    for i in range(N):
        chain.corrupt_next_answer(i)
        s = rd.read_angles()
        assert list(np.flatnonzero(~s.valid)) == [i]
        assert s.status[i] == SensorStatus.LINK_ERROR and s.raw_counts[i] == -1
        assert rd.parity_errors == i + 1
    assert rd.read_angles().valid.all()
    assert all(even_parity_ok(w) for data in sent for w in bytes_to_words(data))   # ours too
    assert chain.errors == {}


def test_an_error_flag_is_cleared_and_reported():
    """A command garbled on MOSI: the chip flags EF on its next answers; the reader invalidates
    them, sends CLEAR ERROR FLAG, reports the parity error and reads valid angles again."""
    chain = As5048Chain(Angles(np.full(N, 0.4)), quiet_model())
    rd = ChainReader(chain, N)
    rd.read_angles()
    assert rd.read_angles().valid.all()
    chain.corrupt_next_command(5)
    a = rd.read_angles()               # its command is garbled now; the answers are older
    assert a.valid.all()
    b = rd.read_angles()               # EF in chip 5's answer
    assert list(np.flatnonzero(~b.valid)) == [5] and b.status[5] == SensorStatus.LINK_ERROR
    c = rd.read_angles()               # CLEAR sent, EF still set; the follow-up reads the bits
    assert not c.valid[5] and c.errors == ((5, ERR_PARITY),)
    assert rd.error_counts == {"parity": 1} and rd.error_flags == 2
    d = rd.read_angles()
    assert d.valid.all() and d.errors == ()
    assert chain.commands[CLEAR_ERROR_FLAG] == 1 and chain.errors == {"parity": 1}


def test_a_framing_error_is_cleared_on_every_chip():
    chain = As5048Chain(Angles(np.full(N, 0.4)), quiet_model())
    rd = ChainReader(chain, N)
    rd.read_angles()
    chain.xfer2([0xFF] * 3)            # 24 clocks: not whole words
    s = rd.read_angles()
    assert not s.valid.any()
    c = rd.read_angles()
    assert sorted(c.errors) == [(i, ERR_FRAMING) for i in range(N)]
    rd.read_angles()
    assert rd.read_angles().valid.all()


def test_diagnostics_report_a_weak_or_strong_magnet():
    chain = As5048Chain(Angles(np.full(N, 0.4)), quiet_model())
    rd = ChainReader(chain, N, diag_every=5)
    for _ in range(6):
        rd.read_angles()
    chain.set_magnet(2, "weak")
    chain.set_magnet(9, "strong")
    seen = [rd.read_angles() for _ in range(6)]          # a diagnostics read comes within 5
    last = seen[-1]
    assert last.status[2] == SensorStatus.MAG_WEAK and last.status[9] == SensorStatus.MAG_STRONG
    assert list(np.flatnonzero(~last.valid)) == [2, 9]
    assert rd.diagnostics[2].agc == 255 and rd.diagnostics[2].comp_high and rd.diagnostics[2].ocf
    assert rd.diagnostics[9].agc == 0 and rd.diagnostics[9].comp_low
    assert all(s.valid[0] for s in seen)                  # diagnostics cost no angle
    chain.set_magnet(2, "ok")
    for _ in range(5):
        s = rd.read_angles()
    assert s.valid[2] and not s.valid[9]
    assert rd.read_register(MAGNITUDE)[9] == 12000


def test_a_stuck_miso_is_caught():
    """Stuck high reads 0xFFFF: EF set, invalid at once. Stuck low reads 0x0000, a valid-looking
    angle 0 with good parity: only the frozen check catches it, after its 0.1 s."""
    clock = FakeClock()
    chain = As5048Chain(Angles(np.full(N, 0.4)), EncoderModel(EncoderModelParams(seed=4)))
    rd = ChainReader(chain, N, clock_ns=clock)
    for _ in range(3):
        clock.advance(0.002)
        rd.read_angles()
    chain.stuck_miso = 0xFF
    clock.advance(0.002)
    s = rd.read_angles()
    assert not s.valid.any() and (s.status == SensorStatus.LINK_ERROR).all()
    chain.stuck_miso = 0x00
    t0 = None
    for _ in range(100):
        clock.advance(0.002)
        s = rd.read_angles()
        if t0 is None and s.valid.any():
            t0 = s.t_sample_mono_ns
        if s.frozen.all():
            break
    assert s.frozen.all() and not s.valid.any()
    assert (s.t_sample_mono_ns - t0) * 1e-9 == pytest.approx(0.1, abs=0.005)


def test_open_spidev_says_the_package_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "spidev", None)        # import spidev -> ImportError
    with pytest.raises(SpiError, match=r"spidev.*umarm\[onboard\]"):
        open_spidev(0, 0, 1_000_000)
    with pytest.raises(EncoderParamError, match="10 MHz"):
        open_spidev(0, 0, 20_000_000)


# --- the sensor model ----------------------------------------------------------------------------

def test_quantisation_is_one_count_of_2pi_over_16384():
    model = quiet_model(1)
    q = np.linspace(0.0, 0.05, 20001)
    counts = np.array([model.measure_counts([x])[0] for x in q[::40]])
    assert set(np.diff(counts)) <= {0, 1} and counts[-1] - counts[0] == round(q[::40][-1] / LSB)
    c = model.measure_counts(q[:, None])[:, 0]
    assert np.max(np.abs(c * LSB - q)) <= LSB / 2 + 1e-12
    assert RAD_PER_COUNT == LSB


def test_the_noise_has_the_configured_rms():
    sigma = 5 * LSB
    model = EncoderModel(EncoderModelParams(n_sensors=1, noise_rms_rad=sigma, harmonic1_rad=0.0,
                                            harmonic2_rad=0.0, offsets_rad=(1.0,), seed=7))
    x = model.measure_counts(np.zeros((40000, 1)))[:, 0] * LSB
    assert np.std(x) == pytest.approx(math.sqrt(sigma**2 + LSB**2 / 12), rel=0.03)
    assert np.mean(x) == pytest.approx(1.0, abs=LSB / 10)
    assert EncoderModelParams().noise_rms_rad == pytest.approx(math.radians(0.06))    # data sheet


def test_the_eccentricity_error_is_the_configured_harmonics():
    a1, p1, a2, p2 = 0.01, 0.3, 0.004, -1.0
    model = EncoderModel(EncoderModelParams(n_sensors=1, noise_rms_rad=0.0, offsets_rad=(0.0,),
                                            harmonic1_amps_rad=(a1,), harmonic1_phases_rad=(p1,),
                                            harmonic2_amps_rad=(a2,), harmonic2_phases_rad=(p2,)))
    th = np.linspace(0.0, 2 * math.pi, 4096, endpoint=False)
    err = model.measure_counts(th[:, None])[:, 0] * LSB - th
    err = (err + math.pi) % (2 * math.pi) - math.pi
    basis = np.stack([np.sin(th), np.cos(th), np.sin(2 * th), np.cos(2 * th), np.ones_like(th)], axis=1)
    c, *_ = np.linalg.lstsq(basis, err, rcond=None)
    assert math.hypot(c[0], c[1]) == pytest.approx(a1, abs=2e-5)
    assert math.atan2(c[1], c[0]) == pytest.approx(p1, abs=5e-3)
    assert math.hypot(c[2], c[3]) == pytest.approx(a2, abs=2e-5)
    assert math.atan2(c[3], c[2]) == pytest.approx(p2, abs=5e-3)
    assert abs(c[4]) < 2e-5
    shape = a1 * np.sin(th + p1) + a2 * np.sin(2 * th + p2)
    assert np.max(np.abs(err - shape)) <= LSB / 2 + 1e-12              # nothing else but rounding


def test_offsets_and_directions_invert():
    p = EncoderModelParams(directions=tuple([1, -1] * 6), seed=5)
    model = EncoderModel(p)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-2.5, 2.5, N)
        err = model.joint_rad(model.measure_counts(q)) - q
        assert np.max(np.abs(err)) < math.radians(0.7) + 6 * p.noise_rms_rad
    defaults = EncoderModel()
    assert np.all(defaults.amps_rad <= np.radians([0.5, 0.2]))          # the data-sheet budget
    with pytest.raises(EncoderParamError):
        EncoderModelParams(directions=(1,) * 11)


def test_sensor_errors_and_bad_frames_come_at_their_rates():
    model = EncoderModel(EncoderModelParams(sensor_error_prob=0.05, bad_frame_prob=0.1, seed=9))
    errs = np.array([model.sensor_errors() for _ in range(4000)])
    assert errs.mean() == pytest.approx(0.05, rel=0.1)
    assert np.mean([model.bad_frame() for _ in range(4000)]) == pytest.approx(0.1, rel=0.15)


def test_a_reader_behind_hands_on_only_the_newest_frame_of_a_read():
    """The estimate, controller and bridge run on the reader's thread in a composed loop: when
    it falls behind, the frames that piled up are passed over (counted), not worked through one
    by one while the controller refuses each as too old."""
    calls: list[tuple[int, int]] = []

    def slow(r: HubReading) -> None:
        calls.append((r.frame.seq, time.monotonic_ns()))
        if len(calls) == 5:
            time.sleep(0.05)                           # 25 frames pile up meanwhile

    with HubEmulator(rest_angles(), EncoderModel(), rate_hz=500.0) as emu, \
            HubReader(emu.port, on_reading=slow) as rd:
        wait_for(lambda: len(calls) >= 20, what="readings after the stall")
        st_ = rd.stats()
    seqs = [s for s, _ in calls]
    jump = seqs[5] - seqs[4]
    assert jump >= 10, seqs[:10]                       # the next one handed on is the newest
    assert st_.dropped >= jump - 1
    assert all(b - a >= 1 for a, b in zip(seqs, seqs[1:], strict=False))


def test_a_failing_callback_is_counted_and_the_reader_goes_on():
    calls = []

    def boom(r: HubReading) -> None:
        calls.append(r.frame.seq)
        if len(calls) == 1:
            raise RuntimeError("a bug in the estimator")

    with HubEmulator(rest_angles(), EncoderModel(), rate_hz=500.0) as emu, \
            HubReader(emu.port, on_reading=boom) as rd:
        wait_for(lambda: len(calls) >= 10, what="readings after the failure")
        assert rd.stats().callback_errors == 1 and rd.state == "up" and rd.error is None
