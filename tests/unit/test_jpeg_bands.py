"""Banded JPEG encoding (sim.camera.jpeg_bands): the spliced bytes are libjpeg's own whole-frame
encoding, and the renderer's band keys name bands whose pixels really are identical."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import simplejpeg

from mavlink_bridge.jpeg_layout import BAND_PX, split_scan
from mavlink_bridge.rotations import euler_to_quat, quat_to_R
from sim.camera.in_loop import SimCamera
from sim.camera.jpeg_bands import BandJpegEncoder
from sim.camera.render import (
    GROUND_BGR,
    ROW_GROUND,
    ROW_SKY,
    SKY_BGR,
    Calibration,
    Renderer,
    Sphere,
)
from sim.camera.render_cli import straight_line_truth
from sim.scenarios.scenario import load_scenario

DEFAULT_CAL = Path(__file__).parents[2] / "sim" / "data" / "cameras" / "default_640x480.yaml"
RED = (30, 30, 220)


def _noisy_image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[: h // 2] = (228, 190, 150)
    img[h // 2 :] = (70, 110, 100)
    cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), 40, RED, -1)
    n = np.rint(rng.normal(0, 3, img.shape)).astype(np.int16)
    return np.clip(img.astype(np.int16) + n, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("size", [(480, 640), (240, 320), (64, 48)])
@pytest.mark.parametrize("chroma_444", [False, True])
def test_banded_encoding_is_libjpegs_whole_frame_encoding(size, chroma_444):
    """Bands encoded in runs and spliced between cached ones: the bytes equal libjpeg's
    one-call encoding with a restart marker per band, and decode to the pixels of the frame
    encoded without restart markers (the markers change the bytes, not the image)."""
    h, w = size
    enc = BandJpegEncoder(w, h, 90, chroma_444)
    assert enc.banded and enc.n_bands == h // BAND_PX
    rng = np.random.default_rng(5)
    plain_params = [cv2.IMWRITE_JPEG_QUALITY, 90]
    if chroma_444:
        plain_params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    for k in range(3):
        img = _noisy_image(rng, h, w)
        got = enc.encode(img)  # one run of every band
        assert got == enc.encode_whole(img), f"image {k}: spliced bytes differ from libjpeg's"
        for every in (2, 3):  # cached bands between fresh runs of 1 and 2 bands
            keys = [(k, every, b) if b % every == 0 else None for b in range(enc.n_bands)]
            enc.encode(img, keys)  # fills the cache
            spliced = enc.encode(img, keys)
            assert spliced == got, f"image {k}: splicing runs between every {every} differs"
        plain = cv2.imencode(".jpg", img, plain_params)[1].tobytes()
        assert plain != got  # the restart markers are there
        a = simplejpeg.decode_jpeg(got, colorspace="BGR", strict=True)
        b = simplejpeg.decode_jpeg(plain, colorspace="BGR", strict=True)
        assert np.array_equal(a, b), f"image {k}: restart markers changed the decoded pixels"
        half = cv2.imdecode(np.frombuffer(got, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
        half_plain = cv2.imdecode(np.frombuffer(plain, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
        assert np.array_equal(half, half_plain), f"image {k}: half-scale decode differs"
    n = enc.n_bands
    assert enc.bands_reused == 3 * (len(range(0, n, 2)) + len(range(0, n, 3)))


def test_sizes_off_the_band_grid_are_encoded_whole():
    """A size that is not whole bands and MCUs: one plain libjpeg encode, no restart markers."""
    img = _noisy_image(np.random.default_rng(1), 120, 100)  # 100 is not a multiple of 16
    enc = BandJpegEncoder(100, 120, 85)
    assert not enc.banded
    want = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
    assert enc.encode(img, [None] * 7) == want


def test_bad_input_is_refused_with_what_was_wrong():
    enc = BandJpegEncoder(64, 48, 90)
    with pytest.raises(ValueError, match=r"\(48, 64, 3\) uint8"):
        enc.encode(np.zeros((48, 64), np.uint8))
    with pytest.raises(ValueError, match="2 band keys for 3 bands"):
        enc.encode(np.zeros((48, 64, 3), np.uint8), [None, None])
    with pytest.raises(ValueError, match=r"jpeg_quality must be 1\.\.100, got 0"):
        BandJpegEncoder(64, 48, 0)
    with pytest.raises(ValueError, match="SOI"):
        split_scan(b"not a jpeg")
    with pytest.raises(ValueError, match="marker expected"):
        split_scan(b"\xff\xd8\x00\x00\x00\x00\xff\xd9")


def _pose_R_CL(rng: np.random.Generator) -> np.ndarray:
    r, p, y = rng.uniform([-0.5, -0.4, -3.1], [0.5, 0.4, 3.1])
    return quat_to_R(euler_to_quat(r, p, y)).T  # camera axes = body axes here


@pytest.mark.parametrize("noise_px", [0.0, 2.0])
def test_band_keys_name_identical_pixels(noise_px):
    """Bands the renderer names with equal keys hold identical pixels, over attitudes that
    tilt the horizon across the frame and spheres on either side of it; no key for a band a
    sphere touches; none at all with blur or with the camera inside a sphere."""
    cal = Calibration.from_file(DEFAULT_CAL)
    rng = np.random.default_rng(7)
    r = Renderer(cal, noise_px=noise_px, rng=np.random.default_rng(8))
    seen: dict = {}
    keyed = repeats = 0
    for n in range(120):
        # half the frames level (plain bands repeat), half at random attitudes
        R_CL = _pose_R_CL(rng) if n % 2 else np.eye(3)
        spheres = [
            Sphere(f"s{j}", R_CL.T @ [rng.uniform(30, 300), *rng.uniform(-80, 80, 2)], 3.0, RED)
            for j in range(int(rng.integers(0, 3)))
        ]
        img, truths = r.render(R_CL, np.zeros(3), spheres)
        keys = r.band_keys(BAND_PX)
        assert keys is not None and len(keys) == cal.height_px // BAND_PX
        for t in truths:
            if t.bbox is not None:  # a band the sphere's pixels touch has no key
                _, y0, _, y1 = t.bbox
                for b in range(y0 // BAND_PX, (y1 - 1) // BAND_PX + 1):
                    assert keys[b] is None, f"frame {n}: band {b} has sphere {t.name} in it"
        for b, key in enumerate(keys):
            if key is None:
                continue
            keyed += 1
            band = img[b * BAND_PX : (b + 1) * BAND_PX].copy()
            # all of it the named background (sky and ground are 80+ grey levels apart)
            colour = {ROW_SKY: SKY_BGR, ROW_GROUND: GROUND_BGR}[key[1]]
            off = np.abs(band.astype(int) - colour).max()
            assert off <= 6 * noise_px + 1, f"frame {n} band {b}: {off} levels off {colour}"
            if key in seen:
                repeats += 1
                assert np.array_equal(seen[key], band), f"frame {n} band {b}: key {key} reused"
            else:
                seen[key] = band
    assert keyed > 30 * 120 // 2 and repeats > keyed // 2, (keyed, repeats)
    blurred = Renderer(cal, blur_px=1.0)
    blurred.render(np.eye(3), np.zeros(3), [])
    assert blurred.band_keys(BAND_PX) is None
    r.render(np.eye(3), np.zeros(3), [Sphere("around", np.array([1.0, 0, 0]), 5.0, RED)])
    assert r.band_keys(BAND_PX) is None
    assert r.band_keys(7) is None  # 480 rows are not whole 7-row bands


def test_paper_frames_reuse_bands_and_keep_libjpegs_bytes():
    """The paper camera along its start line (through both spheres): the simulator's encode,
    with bands reused, gives the whole-frame encoding's bytes on every frame, and reuses
    most plain bands once the cache has seen the noise windows."""
    sc = load_scenario("paper")
    cam = SimCamera(sc, np.random.default_rng(2))
    enc = BandJpegEncoder(cam.calibration.width_px, cam.calibration.height_px, 90)
    for i in range(400):
        fr = cam.render(straight_line_truth(sc, 25.0 * i / 400))
        got = enc.encode(fr.image_bgr, fr.band_keys)
        assert got == enc.encode_whole(fr.image_bgr), f"frame {i}: reused bands changed bytes"
    assert enc.bands_reused > 0.5 * (enc.bands_reused + enc.bands_encoded)


@pytest.mark.parametrize("max_cached", [8192, 40])
def test_bands_the_encoder_holds_need_not_be_painted(max_cached, monkeypatch):
    """The simulator renders with its encoder's cache (Renderer.render(reused=...)): the
    bands whose encoding the encoder holds are left unpainted, and the JPEG is still, byte
    for byte, that of the fully painted frame. Also with a cache that fills and is cleared
    within a frame (40 bands: 30 make a frame)."""
    from sim.camera import jpeg_bands

    monkeypatch.setattr(jpeg_bands, "MAX_CACHED_BANDS", max_cached)
    sc = load_scenario("paper")
    lazy, full = (SimCamera(sc, np.random.default_rng(7)) for _ in range(2))
    W, H = lazy.calibration.width_px, lazy.calibration.height_px
    enc_lazy, enc_full = BandJpegEncoder(W, H, 90), BandJpegEncoder(W, H, 90)
    unpainted = 0
    for i in range(150):
        tr = straight_line_truth(sc, 25.0 * i / 150)
        fl = lazy.render(tr, enc_lazy.cached_bands)
        ff = full.render(tr)
        # the same bands named (keys lead with their renderer's token; None: camera inside)
        untokened = [None if fr.band_keys is None else [k and k[1:] for k in fr.band_keys]
                     for fr in (fl, ff)]  # fmt: skip
        assert untokened[0] == untokened[1] and not ff.unpainted_bands
        for b in fl.unpainted_bands:
            assert fl.band_keys[b] in enc_lazy.cached_bands, f"frame {i}: band {b} not held"
        painted = np.ones(H, bool)
        for b in fl.unpainted_bands:
            painted[b * BAND_PX : (b + 1) * BAND_PX] = False
        assert np.array_equal(fl.image_bgr[painted], ff.image_bgr[painted]), f"frame {i}"
        got = enc_lazy.encode(fl.image_bgr, fl.band_keys)
        assert got == enc_full.encode_whole(ff.image_bgr), f"frame {i}: bytes differ"
        unpainted += len(fl.unpainted_bands)
    share = unpainted / (150 * H // BAND_PX)
    if max_cached > 1000:
        assert share > 0.5, f"only {share:.0%} of bands unpainted"
    else:  # the small cache was cleared time and again, and bands were still left out
        assert enc_lazy.bands_encoded > 10 * max_cached and unpainted > 0


def test_distractor_frames_reuse_bands_and_keep_their_pixels():
    """With the ``distractors`` preset's boxes drawn over the render, the bands the boxes
    do not touch are still named and reused (rendered with the encoder's cache, as the
    simulator does), and the JPEG is, byte for byte, the whole-frame encoding of the frame
    drawn the plain way: the full render, then the boxes over it."""
    sc = load_scenario("paper", ("distractors",))
    lazy, ref = SimCamera(sc, np.random.default_rng(5)), SimCamera(sc, np.random.default_rng(5))
    W, H = lazy.calibration.width_px, lazy.calibration.height_px
    enc, enc_ref = BandJpegEncoder(W, H, 90), BandJpegEncoder(W, H, 90)
    box_frames = 0
    for i in range(200):
        tr = straight_line_truth(sc, 25.0 * i / 200)
        fl = lazy.render(tr, enc.cached_bands)
        R_CL = ref.R_CL(tr)
        img, _ = ref.renderer.render(R_CL, tr.position_ned_m, ref.spheres_at(tr.time_s))
        box_frames += ref.boxes.draw(img, R_CL, tr.position_ned_m, ref.calibration) > 0
        got = enc.encode(fl.image_bgr, fl.band_keys)
        assert got == enc_ref.encode_whole(img), f"frame {i}: bytes differ"
    assert box_frames > 100, box_frames
    assert enc.bands_reused > 0.3 * (enc.bands_reused + enc.bands_encoded), (
        enc.bands_reused,
        enc.bands_encoded,
    )
