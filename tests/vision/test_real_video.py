"""The vision steps on the real AR.Drone 2.0 capture (a drone standing on a desk, no laser)."""

from __future__ import annotations

import numpy as np

from gcs.link.ardrone.pave import PaveSplitter, decode_pave_frames
from gcs.link.video import H264Decoder
from gcs.vision.flow import FlowBalancer
from gcs.vision.laser import RangeFinder
from gcs.vision.overlay import draw_overlay


def test_flow_tracks_the_real_frames_and_the_laser_says_invalid(ardrone_captures):
    decoder = H264Decoder()
    packets = PaveSplitter().feed(ardrone_captures["pave.bin"].read_bytes())
    frames = [frame for packet in packets for frame in decode_pave_frames(decoder, packet)]
    assert len(frames) >= 10 and frames[0].image.shape == (360, 640, 3)
    balancer, finder = FlowBalancer(), RangeFinder()
    results = []
    for frame in frames:
        flow = balancer.step(frame.image, frame.t_s)
        laser = finder.step(frame.image, frame.t_s)
        assert not laser.valid and np.isnan(laser.range_m) and laser.reason
        assert np.isinf(laser.ttc_s)
        draw_overlay(frame.image, flow, laser)
        results.append(flow)
    for flow in results[5:]:  # re-detection (every few frames) fills the hemifields
        assert len(flow.points_left) >= 100 and len(flow.points_right) >= 100
        assert np.all(np.isfinite(flow.flow_left)) and np.all(np.isfinite(flow.flow_right))
        # the drone stands still: sub-pixel flow, so no confidence in any balance
        mean = (flow.sum_left + flow.sum_right) / (len(flow.flow_left) + len(flow.flow_right))
        assert mean < 1.0 and flow.confidence < 0.3
