"""Mission files: SI conversion once, errors that name the file and the key."""

import numpy as np
import pytest

from mavlink_bridge.units import FT_TO_M
from visavoid.companion.mission import MissionError, check_avoid_legs, load_mission

PAPER = "sim/scenarios/missions/paper.toml"


def test_paper_mission_in_si():
    m = load_mission(PAPER)
    np.testing.assert_allclose(m.waypoints[0].position_ned_m, np.array([1800, 0, -400]) * FT_TO_M)
    np.testing.assert_allclose(m.waypoints[1].position_ned_m, np.array([2000, 0, -400]) * FT_TO_M)
    assert m.waypoints[0].avoid and not m.waypoints[1].avoid
    assert m.cruise_speed_m_s == pytest.approx(50 * FT_TO_M)
    assert m.avoidance.d_m == pytest.approx(100 * FT_TO_M)
    assert m.avoidance.r0_for_track(0) == pytest.approx(300 * FT_TO_M)
    assert m.avoidance.r0_for_track(1) == pytest.approx(800 * FT_TO_M)
    assert m.avoidance.r0_for_track(5) == pytest.approx(800 * FT_TO_M)  # last repeats
    assert m.calibration.is_file()


BASE = """
calibration = "{cal}"
cruise_speed_m_s = 10.0
[[waypoints]]
position_m = [100.0, 0.0, -50.0]
[avoidance]
d_m = 20.0
r0_m = [100.0]
sigma_r_m = 10.0
"""


def _write(tmp_path, text, cal=None):
    if cal is None:
        cal = tmp_path / "cal.yaml"
        cal.write_text("%YAML 1.2\n---\n")
    p = tmp_path / "m.toml"
    p.write_text(text.replace("{cal}", str(cal)))
    return p


def test_minimal_mission_defaults(tmp_path):
    m = load_mission(_write(tmp_path, BASE))
    assert m.waypoints[0].avoid is True
    assert m.avoidance.assignment == "one_to_one"
    assert m.avoidance.ztest_threshold == 3.0
    assert m.arm is False and m.hold_at_end is True
    assert m.camera_latency_s == 0.0


@pytest.mark.parametrize(
    ("edit", "names"),
    [
        (("cruise_speed_m_s = 10.0", "cruise_speed_m_s = 10.0\nbogus = 1"), "'bogus'"),
        (("d_m = 20.0", "d_m = 20.0\nd_ft = 3.0"), "avoidance.d"),
        (("d_m = 20.0", "d_yd = 20.0"), "avoidance.d_yd"),
        (("d_m = 20.0", ""), "avoidance.d_m"),
        (("cruise_speed_m_s = 10.0", "cruise_speed_m_s = -1.0"), "cruise_speed_m_s"),
        (("position_m = [100.0, 0.0, -50.0]", "position_m = [1.0, 2.0]"), "waypoints[0]"),
        (("r0_m = [100.0]", "r0_m = [0.0]"), "avoidance.r0"),
        (("sigma_r_m = 10.0", 'sigma_r_m = 10.0\nassignment = "nearest"'), "assignment"),
        (("[avoidance]", "[avoidance]\nd_mm = 3"), "avoidance.d_mm"),
        (
            ("cruise_speed_m_s = 10.0", "cruise_speed_m_s = 10.0\ncamera_latency_s = -0.1"),
            "camera_latency_s",
        ),
        (
            ("cruise_speed_m_s = 10.0", "cruise_speed_m_s = 10.0\ncamera_latency_s = 2.0"),
            "camera_latency_s",
        ),
        (("[avoidance]", "[avoidance]\nreturn_accel_fraction = 1.5"), "return_accel_fraction"),
        (("[avoidance]", "[avoidance]\nreturn_accel_fraction = -0.1"), "return_accel_fraction"),
        (("[avoidance]", "[avoidance]\nreturn_accel_fraction = nan"), "return_accel_fraction"),
    ],
)
def test_bad_keys_are_named(tmp_path, edit, names):
    text = BASE.replace(*edit)
    assert text != BASE
    with pytest.raises(MissionError, match=names.replace("[", r"\[").replace("]", r"\]")):
        load_mission(_write(tmp_path, text))


def test_transit_legs_and_their_speed_limits(tmp_path):
    m = load_mission("sim/scenarios/missions/ground_start.toml")
    legs = [(w.avoid, w.transit) for w in m.waypoints]
    assert legs == [(False, True), (True, False), (False, False)]
    assert m.arm and m.transit_climb_rate_m_s == 2.5 and m.transit_descent_rate_m_s == 1.0
    top = "cruise_speed_m_s = 10.0"
    m = load_mission(_write(tmp_path, BASE.replace(top, top + "\ntransit_speed_ft_s = 10.0")))
    assert m.transit_speed_m_s == pytest.approx(10 * FT_TO_M) and not m.waypoints[0].transit
    wp = "position_m = [100.0, 0.0, -50.0]"
    with pytest.raises(MissionError, match=r"waypoints\[0\]\.transit.*avoid = false"):
        load_mission(_write(tmp_path, BASE.replace(wp, wp + "\ntransit = true")))
    with pytest.raises(MissionError, match="transit_climb_rate_m_s"):
        load_mission(_write(tmp_path, BASE.replace(top, top + "\ntransit_climb_rate_m_s = 0")))


def test_missing_calibration_and_missing_file(tmp_path):
    with pytest.raises(MissionError, match=r"calibration.*not found"):
        load_mission(_write(tmp_path, BASE, cal=tmp_path / "nope.yaml"))
    with pytest.raises(MissionError, match="not found"):
        load_mission(tmp_path / "absent.toml")


def test_avoid_legs_any_heading_but_not_zero_length_or_vertical(tmp_path):
    """A leg may head anywhere and climb; one with no direction (zero length) or no
    heading to face (vertical) is refused before anything flies, naming the waypoint."""
    m = load_mission(_write(tmp_path, BASE))
    for start in ([0.0, 0.0, -50.0], [150.0, 0.0, -50.0], [100.0, 80.0, -30.0]):
        check_avoid_legs(m, np.array(start))  # north, south, west and climbing: all fine
    with pytest.raises(MissionError, match=r"waypoints\[0\].*length 0.000 m"):
        check_avoid_legs(m, np.array([100.0, 0.0, -50.0]))
    with pytest.raises(MissionError, match=r"waypoints\[0\].*from horizontal"):
        check_avoid_legs(m, np.array([100.0, 0.5, 0.0]))
    two = BASE.replace(
        "[avoidance]", "[[waypoints]]\nposition_m = [100.0, 0.0, -50.0]\n[avoidance]"
    )
    with pytest.raises(MissionError, match=r"waypoints\[1\].*from waypoints\[0\]"):
        load_mission(_write(tmp_path, two))
    up = BASE.replace("[avoidance]", "[[waypoints]]\nposition_m = [100.5, 0.0, -90.0]\n[avoidance]")
    with pytest.raises(MissionError, match=r"waypoints\[1\].*from horizontal"):
        load_mission(_write(tmp_path, up))


def test_yaw_rate_beyond_the_autopilots_limit_is_refused(tmp_path):
    m = load_mission(_write(tmp_path, BASE))
    assert m.yaw_rate_rad_s == pytest.approx(np.radians(30.0))
    fast = "yaw_rate_deg_s = 60.0\n" + BASE
    with pytest.raises(MissionError, match=r"yaw_rate_deg_s.*cannot be reached.*MPC_YAWRAUTO_MAX"):
        load_mission(_write(tmp_path, fast))


def test_a_misspelt_key_is_named_as_unknown_with_the_key_meant(tmp_path):
    """The probe's typo: 'cruise_sped_ft_s' was reported as 'cruise_speed_m_s' missing."""
    typo = BASE.replace("cruise_speed_m_s = 10.0", "cruise_sped_ft_s = 10.0")
    with pytest.raises(
        MissionError,
        match=r"'cruise_sped_ft_s': unknown key "
        r"\(did you mean 'cruise_speed_ft_s'\?\)",
    ):
        load_mission(_write(tmp_path, typo))
    # an unknown key of an optional one: named, with the nearest valid key
    extra = "hold_at_ned = true\n" + BASE
    with pytest.raises(
        MissionError,
        match=r"'hold_at_ned': unknown key "
        r"\(did you mean 'hold_at_end'\?\)",
    ):
        load_mission(_write(tmp_path, extra))
    # nothing close: no guess
    far = "zzz = 1\n" + BASE
    with pytest.raises(MissionError, match=r"'zzz': unknown key$"):
        load_mission(_write(tmp_path, far))


def test_aim_search_is_on_by_default_and_can_be_switched_off(tmp_path):
    from visavoid.companion.run import make_avoider
    from visavoid.core.camera import CameraModel

    cam = CameraModel.from_hfov(640, 480, 60.0)
    assert load_mission(_write(tmp_path, BASE)).avoidance.aim_search
    assert make_avoider(load_mission(_write(tmp_path, BASE)), cam).config.aim_search
    off = BASE.replace("[avoidance]", "[avoidance]\naim_search = false")
    m = load_mission(_write(tmp_path, off))
    assert not m.avoidance.aim_search and not make_avoider(m, cam).config.aim_search
    bad = BASE.replace("[avoidance]", '[avoidance]\naim_search = "yes"')
    with pytest.raises(MissionError, match=r"aim_search"):
        load_mission(_write(tmp_path, bad))


def test_obstacle_motion_reaches_the_avoider_and_bad_values_are_named(tmp_path):
    from visavoid.companion.run import make_avoider
    from visavoid.core.camera import CameraModel

    cam = CameraModel.from_hfov(640, 480, 60.0)
    m = load_mission(_write(tmp_path, BASE))
    assert m.avoidance.obstacle_motion == "static"
    assert make_avoider(m, cam).config.motion_model == "static"
    cv = BASE.replace(
        "[avoidance]",
        '[avoidance]\nobstacle_motion = "constant_velocity"\nobstacle_speed_sigma_ft_s = 30.0',
    )
    av = make_avoider(load_mission(_write(tmp_path, cv)), cam)
    assert av.config.motion_model == "constant_velocity" and av.tracker.moving
    assert av.config.sigma_v_m_s == pytest.approx(30.0 * FT_TO_M)
    for text, key in (
        ('obstacle_motion = "ballistic"', "avoidance.obstacle_motion"),
        ('obstacle_motion = "constant_velocity"\naim_search = false', "avoidance.obstacle_motion"),
        ("obstacle_speed_sigma_m_s = -1.0", "avoidance.obstacle_speed_sigma"),
        ("obstacle_speed_sigma_m_s = 1.0\nobstacle_speed_sigma_ft_s = 3.0", "obstacle_speed_sigma"),
    ):
        bad = BASE.replace("[avoidance]", "[avoidance]\n" + text)
        with pytest.raises(MissionError, match=key):
            load_mission(_write(tmp_path, bad))


def test_mount_uncertainty_reaches_the_tracks_as_states_or_as_noise(tmp_path):
    from visavoid.companion.run import make_avoider
    from visavoid.core.camera import CameraModel

    cam = CameraModel.from_hfov(640, 480, 60.0)
    one = BASE.replace(
        "cruise_speed_m_s = 10.0", "cruise_speed_m_s = 10.0\ncamera_mount_sigma_deg = 1.0"
    )
    av = make_avoider(load_mission(_write(tmp_path, one)), cam)
    assert av.config.mount_states and av.tracker.mount_sigma_rad == pytest.approx(np.radians(1.0))
    noise = one.replace("[avoidance]", "[avoidance]\nmount_states = false")
    assert make_avoider(load_mission(_write(tmp_path, noise)), cam).tracker.mount_sigma_rad == 0.0
    # the paper missions state a real mount's calibration, about a degree
    assert load_mission(PAPER).camera_mount_sigma_rad == pytest.approx(np.radians(1.0))
    for text in ('estimator = "ukf"', 'obstacle_motion = "constant_velocity"'):
        bad = one.replace("[avoidance]", "[avoidance]\n" + text)
        with pytest.raises(MissionError, match=r"avoidance\.mount_states"):
            load_mission(_write(tmp_path, bad))
        load_mission(
            _write(tmp_path, bad.replace("[avoidance]", "[avoidance]\nmount_states = false"))
        )
