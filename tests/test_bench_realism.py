"""bench_realism's verdicts: what is judged against which real folder."""

from benchmarks.bench_realism import verdict


def test_street_folders_judge_every_statistic_within_25_percent_of_the_nearest():
    assert verdict("clusters_40m", 70, [61, 78, 66]) == "ok"
    assert verdict("clusters_40m", 40, [61, 78, 66]) == "OUT"
    assert verdict("ground_roughness_cm", 2.7, [1.23, 1.10, 2.22]) == "ok"


def test_a_test_capture_judges_only_the_sensors_own_statistics():
    assert verdict("clusters_40m", 40, [112], streets=False) == "scene"
    assert verdict("ring_spacing_std_deg", 0.020, [0.021], streets=False) == "ok"
    assert verdict("ring_spacing_std_deg", 0.2, [0.021], streets=False) == "OUT"


def test_the_moving_share_is_judged_on_its_own_1_to_5_percent():
    assert verdict("moving_share", 0.03, [], streets=False) == "ok"
    assert verdict("moving_share", 0.09, [0.0006]) == "OUT"
