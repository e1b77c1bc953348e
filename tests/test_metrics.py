"""Hand-built episodes with known answers for cstwm_envs.metrics (no simulator needed).

Expected values are worked out by hand in each test, never by calling the function under test.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cstwm_envs.metrics import (
    METRIC_NAMES,
    EpisodeLog,
    MetricThresholds,
    aggregate,
    check_termination,
    episode_metrics,
    find_loss_events,
    is_following,
    lost_counter_exceeded,
    markdown_table,
)

V = 0.05  # visible: inside [0.0098, 0.30]
N = 0.0  # not seen
BIG = 0.5  # seen (>= min) but above max_pixel_fraction: not "visible" for following / F
NAN = float("nan")


def make_log(distance, frac, *, contact=None, finished=None, terminated_by="step_limit", reference_length=None, windows=()):
    L = len(distance)
    return EpisodeLog(
        distance=np.asarray(distance, dtype=float),
        target_pixel_fraction=np.asarray(frac, dtype=float),
        contact=np.zeros(L, bool) if contact is None else np.asarray(contact, bool),
        target_finished=np.zeros(L, bool) if finished is None else np.asarray(finished, bool),
        terminated_by=terminated_by,
        reference_length=L if reference_length is None else reference_length,
        event_windows=list(windows),
    )


def assert_metrics(got, expected):
    for key, value in expected.items():
        if isinstance(value, float) and math.isnan(value):
            assert math.isnan(got[key]), f"{key}: expected NaN, got {got[key]}"
        else:
            assert got[key] == pytest.approx(value), f"{key}: expected {value}, got {got[key]}"


# --------------------------------------------------------------------------- #
# Basic metrics
# --------------------------------------------------------------------------- #
def test_following_then_lost_ten_steps():
    # steps 0-5: 2 m, visible -> following and in range; steps 6-9: 5 m, target not seen.
    log = make_log([2.0] * 6 + [5.0] * 4, [V] * 6 + [N] * 4)
    m = episode_metrics(log)
    assert set(m) == set(METRIC_NAMES)
    assert_metrics(
        m,
        {
            "TR": 6 / 10,
            "F": 6 / 10,
            "DRS": 6 / 10,
            "SR": 0.0,  # not following at the last step
            "ES": 0.0,
            "CR": 0.0,
            "CR_contact": 0.0,
            "CR_any": 0.0,
            "contact_rate": 0.0,
            # loss event onset 6 (run 6..9, never re-acquired)
            "Re-acq": 0.0,
            "TTR": NAN,
            "Post-F": 0.0,
            "Rec-ES": 0.0,
            "length": 10.0,
            "lost": 0.0,
            "collision": 0.0,
        },
    )


def test_tr_uses_reference_length_when_cut_short():
    log = make_log([2.0] * 6 + [5.0] * 4, [V] * 6 + [N] * 4, terminated_by="collision", reference_length=25)
    m = episode_metrics(log)
    assert m["TR"] == pytest.approx(6 / 25)
    assert m["collision"] == 1.0 and m["lost"] == 0.0
    assert m["SR"] == 0.0 and m["ES"] == 0.0
    # reference_length < L: the denominator is L
    log = make_log([2.0] * 10, [V] * 10, reference_length=4)
    assert episode_metrics(log)["TR"] == pytest.approx(10 / 10)


def test_sr_with_target_finished_and_distance_out_of_range():
    # last step 0.8 m: following (<= 3 m, visible) but below range_min = 1 m.
    distance = [2.0, 2.0, 2.0, 0.8]
    frac = [V] * 4
    not_finished = make_log(distance, frac, finished=[False] * 4)
    finished = make_log(distance, frac, finished=[False, False, True, True])
    assert episode_metrics(not_finished)["SR"] == 1.0
    assert episode_metrics(finished)["SR"] == 0.0
    # finished and in range -> success
    ok = make_log([2.0, 2.0, 2.0, 2.5], frac, finished=[False, False, True, True])
    assert episode_metrics(ok)["SR"] == 1.0
    # following at the last step but ended by 'lost' -> no success
    lost = make_log([2.0] * 4, frac, terminated_by="lost")
    assert episode_metrics(lost)["SR"] == 0.0 and episode_metrics(lost)["lost"] == 1.0


def test_following_needs_distance_and_pixel_band():
    d = np.array([3.0, 3.01, 2.0, 2.0, 2.0, 2.0])
    f = np.array([V, V, 0.0098, 0.0097, 0.30, 0.31])
    np.testing.assert_array_equal(is_following(d, f), [True, False, True, False, True, False])


def test_cr_threshold_is_strict():
    at = make_log([2.0, 0.5, 2.0], [V] * 3)
    below = make_log([2.0, 0.4999, 2.0], [V] * 3)
    assert episode_metrics(at)["CR"] == 0.0
    m = episode_metrics(below)
    assert m["CR"] == 1.0 and m["CR_contact"] == 0.0 and m["CR_any"] == 1.0
    touched = make_log([2.0, 2.0, 2.0], [V] * 3, contact=[False, True, False])
    m = episode_metrics(touched)
    assert m["CR"] == 0.0 and m["CR_contact"] == 1.0 and m["CR_any"] == 1.0
    assert m["ES"] == 0.0  # contact forbids episode success
    assert m["SR"] == 1.0  # EVT-Bench SR does not look at contacts


def test_contact_rate_counts_contact_steps():
    # slide semantics: the episode goes on after a contact, so contact steps accumulate
    slid = make_log([2.0] * 8, [V] * 8, contact=[False, True, True, False, False, True, False, False])
    m = episode_metrics(slid)
    assert m["contact_rate"] == pytest.approx(3 / 8)
    assert m["CR_contact"] == 1.0 and m["CR"] == 0.0 and m["CR_any"] == 1.0 and m["collision"] == 0.0
    # stop semantics: the first contact is the last step
    stopped = make_log([2.0] * 4, [V] * 4, contact=[False, False, False, True], terminated_by="collision")
    assert episode_metrics(stopped)["contact_rate"] == pytest.approx(1 / 4)
    assert episode_metrics(make_log([2.0] * 4, [V] * 4))["contact_rate"] == 0.0


def test_f_and_drs_differ_on_pixel_band():
    # In range everywhere; steps 0-1 too close in the image (BIG), steps 2-3 visible.
    log = make_log([2.0] * 4, [BIG, BIG, V, V])
    m = episode_metrics(log)
    assert m["DRS"] == pytest.approx(1.0)
    assert m["F"] == pytest.approx(2 / 4)
    # 3.0 m is in range, 3.5 m and 0.9 m are not
    m = episode_metrics(make_log([3.0, 3.5, 0.9, 1.0], [V] * 4))
    assert m["DRS"] == pytest.approx(2 / 4) and m["F"] == pytest.approx(2 / 4)


def test_episode_success_conditions():
    assert episode_metrics(make_log([2.0] * 4, [V] * 4))["ES"] == 1.0
    # F = 2/4 = 0.5 >= 0.5, following at last step -> success
    assert episode_metrics(make_log([2.0] * 4, [N, N, V, V]))["ES"] == 1.0
    # F = 2/5 = 0.4 < 0.5 -> failure
    assert episode_metrics(make_log([2.0] * 5, [N, N, N, V, V]))["ES"] == 0.0
    # F = 3/4 but not following at the last step (3.5 m > 3 m)
    assert episode_metrics(make_log([2.0, 2.0, 2.0, 3.5], [V] * 4))["ES"] == 0.0
    # distance collision (0.4 m) forbids success
    assert episode_metrics(make_log([2.0, 0.4, 2.0, 2.0, 2.0], [V] * 5))["ES"] == 0.0
    # ended by collision
    assert episode_metrics(make_log([2.0] * 4, [V] * 4, terminated_by="collision"))["ES"] == 0.0


# --------------------------------------------------------------------------- #
# Loss events and recovery
# --------------------------------------------------------------------------- #
def test_loss_event_needs_three_steps():
    two = [V, V, N, N, V, V, V, V]
    three = [V, V, N, N, N, V, V, V]
    assert find_loss_events(np.array(two)) == []
    assert find_loss_events(np.array(three)) == [(2, 4)]
    m2 = episode_metrics(make_log([2.0] * 8, two))
    assert_metrics(m2, {"Re-acq": NAN, "TTR": NAN, "Post-F": NAN, "Rec-ES": NAN})
    m3 = episode_metrics(make_log([2.0] * 8, three))
    # onset 2, re-acquired at 5 -> TTR 3; Post-F over steps 5..7 = 3/3; F = 5/8 -> ES 1
    assert_metrics(m3, {"Re-acq": 1.0, "TTR": 3.0, "Post-F": 1.0, "Rec-ES": 1.0, "ES": 1.0})


def test_unseen_from_start_is_not_a_loss_event():
    assert find_loss_events(np.array([N, N, N, N, V, V])) == []
    assert find_loss_events(np.array([N, N, N, V, N, N, N])) == [(4, 6)]


def test_reacquisition_needs_two_consecutive_steps_and_post_f():
    #        0  1  2  3  4  5  6  7  8  9  10 11
    frac = [V, V, V, N, N, N, V, N, N, V, V, V]
    dist = [2.0] * 11 + [3.5]
    m = episode_metrics(make_log(dist, frac))
    # onset 3; the blip at 6 is followed by an unseen step -> not re-acquired; steps 9,10 -> r = 9
    # TTR = 9 - 3 = 6; Post-F over 9..11: steps 9,10 ok, 11 out of range -> 2/3
    # F = steps {0,1,2,6,9,10} / 12 = 0.5; last step 3.5 m not following -> ES 0 -> Rec-ES 0
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 6.0, "Post-F": 2 / 3, "F": 0.5, "ES": 0.0, "Rec-ES": 0.0})


def test_single_blip_at_end_is_not_reacquired():
    m = episode_metrics(make_log([2.0] * 6, [V, V, N, N, N, V]))
    assert_metrics(m, {"Re-acq": 0.0, "TTR": NAN, "Post-F": 0.0, "Rec-ES": 0.0})


def test_reacquisition_counts_seen_target_above_max_fraction():
    # BIG pixels are seen (re-acquired) but not visible for F.
    m = episode_metrics(make_log([2.0] * 8, [V, V, N, N, N, BIG, BIG, V]))
    # onset 2, r = 5, TTR 3; Post-F over 5..7 = 1/3
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 3.0, "Post-F": 1 / 3})


def test_rec_es_true_when_reacquired_and_successful():
    frac = [V] * 4 + [N] * 3 + [V] * 8  # L = 15
    m = episode_metrics(make_log([2.0] * 15, frac))
    # F = 12/15 = 0.8, following at the end -> ES 1; onset 4, r = 7, TTR 3, Post-F = 8/8
    assert_metrics(m, {"F": 0.8, "ES": 1.0, "Re-acq": 1.0, "TTR": 3.0, "Post-F": 1.0, "Rec-ES": 1.0})


def test_window_never_lost_counts_as_challenge_met():
    dist = [2.0] * 10 + [3.5, 3.5]  # L = 12
    log = make_log(dist, [V] * 12, windows=[("occlusion", 5, 8)])
    m = episode_metrics(log)
    # Post-F over steps 5..11: 5 of 7 in range; F = 10/12 but last step not following -> ES 0
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 0.0, "Post-F": 5 / 7, "ES": 0.0, "Rec-ES": 0.0})
    # same without the two far steps: ES 1 -> Rec-ES 1, Post-F 1
    m = episode_metrics(make_log([2.0] * 12, [V] * 12, windows=[("occlusion", 5, 8)]))
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 0.0, "Post-F": 1.0, "ES": 1.0, "Rec-ES": 1.0})


def test_window_selects_loss_event_inside_it():
    #        0  1  2  3  4  5  6  7  8  9  10 11 12 13 14 15 16 17 18 19
    frac = [V, N, N, N, V, V, V, V, V, V, V, V, N, N, N, N, V, V, V, V]
    # events: (1, 3) before the window, (12, 15) inside the window (14, 18): onset 12 >= 14 - 2
    log = make_log([2.0] * 20, frac, windows=[("distractor", 14, 18), ("occlusion", 1, 2)])
    m = episode_metrics(log)
    # onset 12, r = 16 -> TTR 4; Post-F over 16..19 = 1
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 4.0, "Post-F": 1.0})
    # Without windows the first event (onset 1, r = 4) is scored
    m = episode_metrics(make_log([2.0] * 20, frac))
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 3.0, "Post-F": 12 / 16})


def test_window_ignores_loss_event_that_ended_before_it():
    frac = [V, N, N, N, V, V, V, V, V, V, V, V]  # event (1, 3); window starts at 7: 3 < 7 - 2
    m = episode_metrics(make_log([2.0] * 12, frac, windows=[("occlusion", 7, 9)]))
    assert_metrics(m, {"Re-acq": 1.0, "TTR": 0.0, "Post-F": 5 / 5})


def test_window_counts_loss_still_ongoing_at_window_start():
    # lost from step 2 on and never re-acquired; window (6, 8): the target is lost through it
    frac = [V, V] + [N] * 10
    m = episode_metrics(make_log([2.0] * 12, frac, windows=[("occlusion", 6, 8)]))
    assert_metrics(m, {"Re-acq": 0.0, "TTR": NAN, "Post-F": 0.0, "Rec-ES": 0.0})


def test_window_after_episode_end_is_undefined():
    m = episode_metrics(make_log([2.0] * 5, [V] * 5, terminated_by="collision", windows=[("occlusion", 10, 12)]))
    assert_metrics(m, {"Re-acq": NAN, "TTR": NAN, "Post-F": NAN, "Rec-ES": NAN})


# --------------------------------------------------------------------------- #
# Lost termination counter
# --------------------------------------------------------------------------- #
def test_lost_counter_fires_on_the_21st_step_beyond_4m():
    assert lost_counter_exceeded(np.full(21, 4.5)) == 20
    assert lost_counter_exceeded(np.full(20, 4.5)) is None
    assert lost_counter_exceeded(np.full(40, 4.0)) is None  # exactly 4 m is not beyond
    # a step back within 4 m resets the counter: 10 beyond, 1 within, then 21 beyond -> 10 + 1 + 20
    assert lost_counter_exceeded(np.array([4.5] * 10 + [3.0] + [4.5] * 25)) == 31
    th = MetricThresholds(lost_steps=2, lost_distance=1.0)
    assert lost_counter_exceeded(np.array([0.5, 1.5, 1.5, 1.5]), th) == 3


def test_check_termination_agrees_with_counter():
    dist = [2.0] * 5 + [4.5] * 21  # fires at step 25 = last step
    check_termination(make_log(dist, [V] * 5 + [N] * 21, terminated_by="lost"))
    with pytest.raises(ValueError, match="terminated_by"):
        check_termination(make_log([2.0] * 10, [V] * 10, terminated_by="lost"))
    with pytest.raises(ValueError, match="terminated_by"):
        check_termination(make_log(dist + [4.5], [V] * 5 + [N] * 22, terminated_by="step_limit"))


# --------------------------------------------------------------------------- #
# Aggregation and table
# --------------------------------------------------------------------------- #
def test_bootstrap_contains_mean_and_is_reproducible():
    values = [0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]
    eps = [{"SR": v} for v in values]
    a = aggregate(eps, n_resamples=500, seed=3)["SR"]
    assert a["mean"] == pytest.approx(0.7) and a["count"] == 10
    assert 0.0 <= a["lo"] < 0.7 < a["hi"] <= 1.0
    assert aggregate(eps, n_resamples=500, seed=3)["SR"] == a


def test_bootstrap_two_points_spans_both():
    # resampled means of {0, 1} are 0, 0.5, 1 with prob 1/4, 1/2, 1/4 -> 2.5 % = 0, 97.5 % = 1
    a = aggregate([{"x": 0.0}, {"x": 1.0}], n_resamples=2000, seed=0)["x"]
    assert (a["mean"], a["lo"], a["hi"], a["count"]) == (0.5, 0.0, 1.0, 2)


def test_bootstrap_degenerate_for_constant_data():
    a = aggregate([{"F": 0.7}] * 6)["F"]
    assert a["lo"] == a["hi"] == a["mean"] == pytest.approx(0.7)
    assert a["count"] == 6


def test_aggregate_ignores_nan():
    eps = [{"TTR": 2.0, "SR": 1.0}, {"TTR": NAN, "SR": 0.0}, {"TTR": 4.0, "SR": 1.0}, {"TTR": NAN, "SR": 1.0}]
    agg = aggregate(eps)
    assert agg["TTR"]["count"] == 2 and agg["TTR"]["mean"] == pytest.approx(3.0)
    assert 2.0 <= agg["TTR"]["lo"] <= 3.0 <= agg["TTR"]["hi"] <= 4.0
    assert agg["SR"]["count"] == 4 and agg["SR"]["mean"] == pytest.approx(0.75)
    empty = aggregate([{"TTR": NAN}, {"TTR": NAN}])["TTR"]
    assert empty["count"] == 0 and math.isnan(empty["mean"]) and math.isnan(empty["lo"])


def test_aggregate_of_episode_metrics():
    logs = [
        make_log([2.0] * 4, [V] * 4),  # no loss -> recovery NaN
        make_log([2.0] * 8, [V, V, N, N, N, V, V, V]),  # TTR 3
    ]
    agg = aggregate([episode_metrics(l) for l in logs])
    assert set(agg) == set(METRIC_NAMES)
    assert agg["TTR"]["count"] == 1 and agg["TTR"]["mean"] == 3.0
    assert agg["length"]["mean"] == pytest.approx(6.0)


def test_markdown_table():
    aggs = {
        "expert": {"SR": {"mean": 0.75, "lo": 0.5, "hi": 1.0, "count": 4}, "TTR": {"mean": NAN, "lo": NAN, "hi": NAN, "count": 0}},
        "pid": {"SR": {"mean": 0.25, "lo": 0.0, "hi": 0.5, "count": 4}, "TTR": {"mean": 3.0, "lo": 2.0, "hi": 4.0, "count": 2}},
    }
    table = markdown_table(aggs, ["SR", "TTR"], precision=2)
    assert table == (
        "| method | SR | TTR |\n"
        "|---|---|---|\n"
        "| expert | 0.75 [0.50, 1.00] | n/a |\n"
        "| pid | 0.25 [0.00, 0.50] | 3.00 [2.00, 4.00] |\n"
    )
    with pytest.raises(ValueError, match="ES"):
        markdown_table(aggs, ["ES"])


# --------------------------------------------------------------------------- #
# Serialisation
# --------------------------------------------------------------------------- #
def test_json_round_trip():
    log = make_log(
        [2.0, 2.5, 0.7, 4.25],
        [V, 0.0, 0.123, BIG],
        contact=[False, True, False, False],
        finished=[False, False, True, True],
        terminated_by="lost",
        reference_length=30,
        windows=[("occlusion", 1, 2)],
    )
    back = EpisodeLog.from_dict(json.loads(json.dumps(log.to_dict())))
    for name in ("distance", "target_pixel_fraction", "contact", "target_finished"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
        assert getattr(back, name).dtype == getattr(log, name).dtype
    assert back.terminated_by == "lost" and back.reference_length == 30
    assert back.event_windows == [("occlusion", 1, 2)]
    a, b = episode_metrics(log), episode_metrics(back)
    assert a.keys() == b.keys()
    for k in a:
        assert (math.isnan(a[k]) and math.isnan(b[k])) or a[k] == b[k]


def test_from_steps():
    steps = [
        {"distance": np.float32(2.0), "target_pixel_fraction": V, "contact": False, "target_finished": np.bool_(False)},
        {"distance": 2.5, "target_pixel_fraction": 0.0, "contact": 1, "target_finished": True, "extra": "ignored"},
    ]
    log = EpisodeLog.from_steps(steps, terminated_by="step_limit", reference_length=5)
    np.testing.assert_allclose(log.distance, [2.0, 2.5])
    np.testing.assert_array_equal(log.contact, [False, True])
    with pytest.raises(ValueError, match="contact"):
        EpisodeLog.from_steps([{"distance": 1.0, "target_pixel_fraction": V, "target_finished": False}], "lost", 5)


# --------------------------------------------------------------------------- #
# Bad input
# --------------------------------------------------------------------------- #
def _kwargs(**over):
    kw = dict(
        distance=[2.0, 2.0, 2.0],
        target_pixel_fraction=[V, V, V],
        contact=[False, False, False],
        target_finished=[False, False, False],
        terminated_by="step_limit",
        reference_length=3,
    )
    kw.update(over)
    return kw


@pytest.mark.parametrize(
    "over, field",
    [
        (dict(distance=[2.0, 2.0]), "distance"),
        (dict(contact=[False, False]), "contact"),
        (dict(distance=[2.0, NAN, 2.0]), "distance"),
        (dict(distance=[2.0, -1.0, 2.0]), "distance"),
        (dict(target_pixel_fraction=[V, NAN, V]), "target_pixel_fraction"),
        (dict(target_pixel_fraction=[V, 1.5, V]), "target_pixel_fraction"),
        (dict(distance=[[2.0, 2.0, 2.0]]), "distance"),
        (dict(contact=[0, 2, 0]), "contact"),
        (dict(target_finished=[0.0, NAN, 0.0]), "target_finished"),
        (dict(terminated_by="timeout"), "terminated_by"),
        (dict(reference_length=0), "reference_length"),
        (dict(reference_length=3.5), "reference_length"),
        (dict(event_windows=[("occlusion", 5, 2)]), "event_windows"),
        (dict(event_windows=[("occlusion", 5)]), "event_windows"),
        (dict(distance=[], target_pixel_fraction=[], contact=[], target_finished=[]), "L >= 1"),
    ],
)
def test_episode_log_rejects_bad_input(over, field):
    with pytest.raises(ValueError, match=field):
        EpisodeLog(**_kwargs(**over))


def test_different_lengths_message_names_fields():
    with pytest.raises(ValueError, match="target_pixel_fraction"):
        EpisodeLog(**_kwargs(target_pixel_fraction=[V, V]))
    with pytest.raises(ValueError, match="distance"):
        is_following(np.array([1.0, 2.0]), np.array([V]))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(range_min=3.0, range_max=1.0), "range_min"),
        (dict(min_pixel_fraction=0.4), "min_pixel_fraction"),
        (dict(max_pixel_fraction=1.5), "max_pixel_fraction"),
        (dict(collision_distance=-0.1), "collision_distance"),
        (dict(follow_max_distance=0.0), "follow_max_distance"),
        (dict(lost_steps=20.5), "lost_steps"),
        (dict(loss_min_steps=0), "loss_min_steps"),
        (dict(reacquire_steps=0), "reacquire_steps"),
        (dict(es_min_following=1.5), "es_min_following"),
        (dict(lost_distance=float("nan")), "lost_distance"),
    ],
)
def test_thresholds_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MetricThresholds(**kwargs)


def test_thresholds_are_frozen():
    th = MetricThresholds()
    with pytest.raises(Exception):
        th.range_min = 0.5  # type: ignore[misc]


def test_aggregate_rejects_bad_input():
    with pytest.raises(ValueError, match="episodes\\[1\\]"):
        aggregate([{"SR": 1.0}, {"TR": 0.5}])
    with pytest.raises(ValueError, match="n_resamples"):
        aggregate([{"SR": 1.0}], n_resamples=0)
    with pytest.raises(ValueError, match="confidence"):
        aggregate([{"SR": 1.0}], confidence=1.5)
