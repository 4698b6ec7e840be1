"""Half-scale decoding with repeated restart intervals reused (visavoid.vision.jpeg_half): the
pixels are simplejpeg's half-scale decode of the whole frame, on the simulator's own
stream, and anything the split cannot take is decoded whole with the same strictness."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.camera.in_loop import SimCamera
from sim.camera.jpeg_bands import BandJpegEncoder
from sim.camera.render_cli import straight_line_truth
from sim.scenarios.scenario import load_scenario
from visavoid.vision.jpeg_half import HalfScaleJpegDecoder, decode_half

W, H = 640, 480


def _paper_stream(n: int, chroma_444: bool = False, quality: int = 90) -> list[bytes]:
    """n frames of the paper scenario along its start line, encoded as the simulator
    streams them (plain background bands spliced from the encoder's cache)."""
    sc = load_scenario("paper")
    cam = SimCamera(sc, np.random.default_rng(3))
    enc = BandJpegEncoder(W, H, quality, chroma_444)
    out = []
    for k in range(n):
        f = cam.render(straight_line_truth(sc, 25.0 * k / n))
        out.append(enc.encode(f.image_bgr, f.band_keys))
    return out


@pytest.fixture(scope="module")
def stream() -> list[bytes]:
    return _paper_stream(150)


@pytest.mark.parametrize("chroma_444", [False, True])
def test_reused_intervals_give_the_whole_frame_half_decode(chroma_444, stream):
    """Frame after frame, with most intervals taken from the cache, every pixel equals
    the whole frame decoded at half scale (the self-check is off: nothing corrects it)."""
    frames = stream if not chroma_444 else _paper_stream(len(stream), chroma_444=True)
    dec = HalfScaleJpegDecoder(verify_frames=0)
    for k, jpg in enumerate(frames):
        got, ref = dec.decode(jpg, W, H), decode_half(jpg, W, H)
        assert ref is not None and got is not None, f"frame {k} did not decode"
        diff = np.argwhere(got != ref)
        assert diff.size == 0, f"frame {k}: {len(diff)} values differ, first at {diff[0]}"
    total = dec.intervals_decoded + dec.intervals_reused
    # the simulator's intervals are 16 rows: one MCU row at 4:2:0, two at 4:4:4
    assert dec.frames_whole == 0 and total == len(frames) * H // 16
    assert dec.intervals_reused > 0.5 * total, (
        f"only {dec.intervals_reused} of {total} intervals reused"
    )


def test_a_jpeg_without_restart_markers_is_decoded_whole():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    jpg = buf.tobytes()
    dec = HalfScaleJpegDecoder()
    got = dec.decode(jpg, W, H)
    assert got is not None and np.array_equal(got, decode_half(jpg, W, H))
    assert (dec.frames_whole, dec.intervals_decoded) == (1, 0)
    assert dec.decode(jpg, W + 16, H) is None  # not the size the stream says


def test_cut_or_corrupt_frames_are_judged_as_the_whole_decode_judges_them(stream):
    dec = HalfScaleJpegDecoder(verify_frames=0)
    for jpg in stream[:5]:
        dec.decode(jpg, W, H)  # fill the cache
    jpg = stream[5]
    cut = jpg[: len(jpg) * 2 // 3] + b"\xff\xd9"
    assert decode_half(cut, W, H) is None and dec.decode(cut, W, H) is None
    # two restart markers out of turn: libjpeg's strict decode rejects it, and so do we
    a = jpg.index(b"\xff\xd2")
    b = jpg.index(b"\xff\xd3")
    swapped = jpg[:a] + b"\xff\xd3" + jpg[a + 2 : b] + b"\xff\xd2" + jpg[b + 2 :]
    assert decode_half(swapped, W, H) is None and dec.decode(swapped, W, H) is None
    # a flipped byte inside an interval: the same verdict, and the same pixels if any
    for pos in np.linspace(len(jpg) // 10, len(jpg) - 10, 12).astype(int):
        if jpg[pos] == 0xFF or jpg[pos - 1] == 0xFF:
            continue
        bad = jpg[:pos] + bytes([jpg[pos] ^ 0x5A]) + jpg[pos + 1 :]
        ref, got = decode_half(bad, W, H), dec.decode(bad, W, H)
        assert (ref is None) == (got is None), f"byte {pos}: verdicts differ"
        assert ref is None or np.array_equal(ref, got), f"byte {pos}: pixels differ"
    assert dec.decode(b"\xff\xd8 not a jpeg", W, H) is None


def test_the_self_check_catches_a_disagreement_and_stops_banding(stream):
    """Were libjpeg to decode an interval differently alone (say, upsampling across
    intervals), the first frames that reuse intervals would show it: poisoned cache entries
    stand in for that here. The frame comes out right, and banding is off from then on."""
    dec = HalfScaleJpegDecoder(verify_frames=2)
    dec.decode(stream[0], W, H)
    assert dec.decode(stream[0], W, H) is not None and dec.verify_left == 1  # checked: agrees
    for px in dec._cache.values():
        px ^= 1  # every cached interval now decodes "differently"
    got = dec.decode(stream[0], W, H)
    assert got is not None and np.array_equal(got, decode_half(stream[0], W, H))
    assert not dec.banding
    whole = dec.frames_whole
    assert np.array_equal(dec.decode(stream[2], W, H), decode_half(stream[2], W, H))
    assert dec.frames_whole == whole + 1


def test_a_new_header_or_a_full_cache_starts_the_cache_afresh(stream):
    """Frames of another quality (other quantisation tables: the same interval bytes could
    mean other pixels) flush the cache; a cache that holds 40 intervals (30 make a frame)
    is started afresh when full. Every frame still decodes to the whole-frame pixels."""
    other = _paper_stream(6, quality=70)
    band_bytes = 8 * (W // 2) * 3
    dec = HalfScaleJpegDecoder(max_cache_bytes=40 * band_bytes, verify_frames=0)

    def check(jpg: bytes, what: str) -> None:
        assert np.array_equal(dec.decode(jpg, W, H), decode_half(jpg, W, H)), what
        assert dec._cache_bytes <= dec.max_cache_bytes, what

    for jpg in (stream[0], stream[0]):
        check(jpg, "stream[0]")
    assert dec.intervals_reused == 30  # the second time, all of it
    for k, jpg in enumerate(other):
        check(jpg, f"other[{k}]")
    assert len(dec._cache) <= 40 and dec._lay is not None and other[-1].startswith(dec._lay.header)
    reused = dec.intervals_reused
    check(other[-1], "other[-1] again")
    assert dec.intervals_reused > reused
    check(stream[1], "stream[1]")  # back to the first tables: decoded afresh
    assert stream[1].startswith(dec._lay.header) and len(dec._cache) == 30


def test_the_detectors_candidate_test_reuses_band_masks_by_interval(stream):
    """The companion's candidate test (the loose red test on the half-scale image) takes
    the mask of each restart interval it has tested before from a cache: the same boxes as
    testing the whole image, frame after frame, and the same detections."""
    from visavoid.core.camera import CameraModel
    from visavoid.vision.detector import MultiScaleDetector, RedSphereDetector
    from visavoid.vision.frames import JpegImage

    dec = HalfScaleJpegDecoder(verify_frames=0)
    keyed, plain = RedSphereDetector(), RedSphereDetector()
    cam = CameraModel.from_file(load_scenario("paper").camera.calibration)
    msd_keyed, msd_plain = MultiScaleDetector(cam), MultiScaleDetector(cam)
    found = 0
    for k, jpg in enumerate(stream):
        half, intervals = dec.decode_intervals(jpg, W, H)
        assert intervals is not None and len(intervals) == H // 16
        got, ref = keyed.loose_candidates(half, intervals), plain.loose_candidates(half)
        assert got == ref, f"frame {k}: candidate boxes differ"
        # the same frame again: every band from the cache, the sphere's too
        assert keyed.loose_candidates(half, intervals) == ref, f"frame {k} again"
        found += len(ref)
        a = msd_keyed.detect(JpegImage(jpg, W, H, dec))
        b = msd_plain.detect(JpegImage(jpg, W, H))
        assert a == b, f"frame {k}: detections differ"
    assert found > 50 and len(keyed._loose_cache) > 0.5 * len(stream) * H // 16 / 10
