"""A live flight through a faulty link: ``gcs serve --link-faults`` flown over REST down the corridor,
with 10 % of the navdata lost and 100 ms bursts of none every 3 s."""

from __future__ import annotations

import pytest

from gcs.config import Config
from gcs.eval.live import LiveOptions, fly_live, live_report
from gcs.sim.world import make_world

LOSSY = "loss=0.1,burst=0.1/3,seed=1"


@pytest.mark.slow
def test_ten_percent_navdata_loss_and_bursts_are_flown_safely_counted_and_the_ekf_stays_honest():
    options = LiveOptions("corridor", 0, duration_s=14.0, link_faults=LOSSY)
    run, figures = fly_live(options)
    result = live_report(run, figures, options, make_world("corridor", 0))
    ekf, station, link = result["ekf"], result["station"], result["station"]["link"]
    injected = link["injected"]
    print(f"navdata: relay dropped {injected['navdata_dropped']} of "
          f"{injected['navdata_dropped'] + injected['navdata_relayed']}; station counted {link['navdata_lost']} lost "
          f"in {link['navdata_gaps']} gaps (longest {link['navdata_longest_gap_s']:.3f} s); EKF final error "
          f"{ekf['final_error_m']} m, ok {ekf['ok_fraction_after_acquisition']} after acquisition, largest error "
          f"while ok {ekf['ok_error_max_m']} m; failsafe hovers {link['failsafe_hovers']}")
    # No crash, and the flight went on: the station answered throughout and the drone flew.
    assert result["distance_m"] > 1.0 and not result["collided"]
    assert ekf["beyond_walls"] == 0
    # The EKF's status is honest: never "ok" with the position more than 1 m off.
    assert ekf["target_acquired_s"] is not None
    assert ekf["ok_over_1m"] == 0, ekf["timeline"]
    # What was lost is counted: every datagram the relay dropped is a gap in the drone's count.
    dropped = injected["navdata_dropped"]
    assert 0.1 < dropped / (dropped + injected["navdata_relayed"]) < 0.2
    assert 0.8 * dropped <= link["navdata_lost"] <= dropped
    assert link["navdata_gaps"] >= 4 and link["navdata_longest_gap_s"] >= 0.1
    # The hover failsafe as configured: 100 ms without navdata is not the 0.5 s that stops a move,
    # nor the silence that wakes the drone again; only a station stalled that long (a loaded
    # machine's) saw one.
    config = Config().ardrone
    if link["navdata_longest_gap_s"] < config.hover_when_silent_s:
        assert link["failsafe_hovers"] == 0
    if link["navdata_longest_gap_s"] < config.navdata_timeout_s:
        assert link["navdata_wakes"] == 0
    # Lost samples are gaps to the estimators, never out-of-order samples.
    assert station["imu_dropped"] == 0 and station["estimator_errors"] == 0
