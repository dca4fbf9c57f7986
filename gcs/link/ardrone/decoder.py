"""The AR.Drone 2.0 decoder without I/O: received bytes and their receive times in, messages out.

Every source of AR.Drone data uses this one decoder, so that they all see the same messages for
the same bytes: the socket link (:class:`gcs.link.ardrone.client.ArDroneLink`), the lock-step
simulator (:class:`gcs.sim.firmware.Lockstep`) and recordings replayed from a file.

- **Navdata** (:meth:`ArDroneDecoder.navdata`, one UDP datagram): decoded, checked (checksum, a
  sequence number newer than the last one), timed by the drone's clock (the time option,
  unwrapped) or, without it, by the receive time, and converted to a
  :class:`~gcs.messages.DroneState` and, with full navdata, an :class:`~gcs.messages.ImuSample`.
- **Video** (:meth:`ArDroneDecoder.video`, bytes of the TCP stream as they come): PaVE split,
  H.264 decoded, each frame timed on the navdata clock, so that frames and IMU samples can be
  fused (:meth:`ArDroneDecoder.frame_time`).

Drops are counted, never raised; so are the packets that never came (the drone's sequence
numbers skipped) and the gaps between those that did. A drone back after a silence with its
clock behind (it rebooted) has its times continued from the last ones, so that time never goes
back for the estimators. :meth:`~ArDroneDecoder.navdata` runs on the event loop and
:meth:`~ArDroneDecoder.video` may run on a decoder thread: the video side reads only the latest
navdata time and the clock offset, each one attribute.
"""

from __future__ import annotations

import dataclasses
import logging
import math

from gcs.errors import ProtocolError
from gcs.link.ardrone.navdata import DroneFlags, Navdata, decode_navdata, to_drone_state, to_imu_sample
from gcs.link.ardrone.pave import PaveSplitter
from gcs.link.clock import ClockMap, Unwrapper
from gcs.link.video import H264Decoder
from gcs.messages import Camera, ChannelHealth, DroneState, Frame, ImuSample

log = logging.getLogger(__name__)

NAVDATA_TIME_PERIOD_S = 2048.0  # the time option keeps seconds in 11 bits
SAME_CLOCK_S = 2.0  # video and navdata timestamps this close are taken to share a clock
NAVDATA_GAP_S = 0.1  # a longer silence between accepted packets is a gap (20 packets at 200 Hz)


@dataclasses.dataclass(frozen=True, slots=True)
class NavdataMessages:
    """What one accepted navdata datagram gave.

    Attributes:
        navdata: the decoded packet (its flags drive the command handshakes).
        state: the drone state, timed as the module docstring says.
        imu: the IMU sample (full navdata only), else ``None``.
        resumed: the first packet after :meth:`ArDroneDecoder.navdata_silent`: the drone may have
            rebooted and forgotten its configuration.
    """

    navdata: Navdata
    state: DroneState
    imu: ImuSample | None
    resumed: bool


@dataclasses.dataclass
class _Channel:
    packets: int = 0
    bytes: int = 0
    drops: int = 0
    last_s: float = -math.inf

    def health(self, now_s: float) -> ChannelHealth:
        return ChannelHealth(now_s - self.last_s, self.packets, self.bytes, self.drops)


class ArDroneDecoder:
    """Decodes one drone's navdata and video (module docstring).

    Args:
        full_navdata: the link asks for full navdata (``general:navdata_demo`` FALSE); frames are
            then held back until the time option tells which clock the IMU is on.
    """

    def __init__(self, full_navdata: bool = True) -> None:
        self._full_navdata = full_navdata
        self._nav = _Channel()
        self._video = _Channel()
        self.checksum_failures = 0
        self.navdata_lost = 0  # packets missing from the drone's count (sequence numbers skipped)
        self.navdata_gaps = 0  # silences longer than NAVDATA_GAP_S between accepted packets
        self.navdata_longest_gap_s = 0.0
        self.clock_restarts = 0  # times the drone's clock started again (a reboot)
        self._epoch_s = 0.0  # added to the drone's times since its clock last started again
        self._last_timed: tuple[float, float] | None = None  # (t_s, received_s) of the last packet with a time
        self._timed_since_silence = True  # False from navdata_silent to the next packet with a time
        self.flags: DroneFlags | None = None
        self.state: DroneState | None = None
        self._last_sequence: int | None = None
        self._nav_time = Unwrapper(NAVDATA_TIME_PERIOD_S)
        self._nav_clock = ClockMap()
        self._video_clock = ClockMap()
        self._latest_nav_t: float | None = None
        self._nav_has_time = False
        self._splitter = PaveSplitter()
        self._h264 = H264Decoder()
        self._closed_stream_drops = 0  # drops of the video streams before the current one
        self._stream_early_frames = 0
        # Where the stream's next frame starts: by the drone's count (without the parameter sets),
        # or by the whole payload, as gcs's simulated drone counted before it counted as the drone.
        self._next_positions: tuple[int, int] | None = None

    # ---------------------------------------------------------------------------------------
    # Navdata

    def navdata(self, datagram: bytes, received_s: float) -> NavdataMessages | None:
        """Decode one navdata datagram received at ``received_s`` (monotonic seconds).

        Returns:
            The messages, or ``None`` when the datagram was dropped (malformed, bad checksum,
            not newer than the last one) and counted.
        """
        self._nav.bytes += len(datagram)
        try:
            navdata = decode_navdata(datagram)
        except ProtocolError as exc:
            self._nav.drops += 1
            log.debug("navdata dropped: %s", exc)
            return None
        if not navdata.checksum_ok:
            self.checksum_failures += 1
            self._nav.drops += 1
            return None
        last = self._last_sequence
        # Not newer than the last packet: reordered or repeated (after a silence the count starts
        # afresh, see navdata_silent).
        if last is not None and navdata.sequence <= last:
            self._nav.drops += 1
            return None
        resumed = last is None and self._nav.packets > 0
        if last is not None:
            self.navdata_lost += navdata.sequence - last - 1
        if self._nav.packets > 0:
            gap_s = received_s - self._nav.last_s
            self.navdata_gaps += gap_s > NAVDATA_GAP_S
            self.navdata_longest_gap_s = max(self.navdata_longest_gap_s, gap_s)
        self._last_sequence = navdata.sequence
        self._nav.packets += 1
        self._nav.last_s = received_s
        self.flags = navdata.flags
        self._nav_has_time = navdata.time is not None
        if self._nav_has_time:
            t_s = self._nav_time(navdata.time.t_s) + self._epoch_s
            if self._timed_since_silence is False and self._last_timed is not None and t_s < self._last_timed[0]:
                t_s = self._clock_restarted(navdata.time.t_s, received_s - self._last_timed[1])
            self._timed_since_silence = True
            self._last_timed = (t_s, received_s)
            self._nav_clock.observe(t_s, received_s)
        else:
            t_s = received_s
        self._latest_nav_t = t_s
        self.state = to_drone_state(navdata, t_s)
        return NavdataMessages(navdata, self.state, to_imu_sample(navdata, t_s), resumed)

    def _clock_restarted(self, drone_t_s: float, silence_s: float) -> float:
        """Back after a silence with the drone's clock behind the last time it gave: the drone
        rebooted and its clock started again. Time goes on from the last one, by the silence,
        so that IMU samples and frames stay in order for whatever integrates them; the clock
        maps are learnt afresh (the video clock restarted too)."""
        self._nav_time = Unwrapper(NAVDATA_TIME_PERIOD_S)
        raw_s = self._nav_time(drone_t_s)
        last_t_s = self._last_timed[0]
        self._epoch_s = last_t_s + max(silence_s, 0.0) - raw_s
        self._nav_clock, self._video_clock = ClockMap(), ClockMap()
        self.clock_restarts += 1
        log.info("the drone's clock started again (a reboot): its time goes on from %.3f s", last_t_s)
        return raw_s + self._epoch_s

    def navdata_silent(self) -> None:
        """The link heard no navdata for a while: whatever answers next may be a rebooted drone
        whose sequence count starts again, and whose clock may have started again."""
        self._last_sequence = None
        self._timed_since_silence = False

    def navdata_health(self, now_s: float, foreign_drops: int = 0) -> ChannelHealth:
        """The navdata channel's counters; ``foreign_drops``: datagrams the link dropped before
        decoding (from another address)."""
        health = self._nav.health(now_s)
        return dataclasses.replace(health, drops=health.drops + foreign_drops)

    # ---------------------------------------------------------------------------------------
    # Video

    def new_video_stream(self) -> None:
        """A new video connection: a fresh PaVE splitter and H.264 decoder (the stream restarts
        on an IDR)."""
        self._closed_stream_drops += self._stream_drops()
        self._splitter, self._h264 = PaveSplitter(), H264Decoder()
        self._stream_early_frames = 0
        self._next_positions = None

    def video(self, data: bytes, received_s: float, camera: Camera = "front") -> list[Frame]:
        """Bytes of the video stream, received at ``received_s``: the frames they complete.

        Frames before the navdata clock is known (:meth:`frame_time`) are dropped and counted.
        """
        self._video.bytes += len(data)
        frames = []
        for packet in self._splitter.feed(data):
            header = packet.header
            expected = self._next_positions
            if expected is not None and header.stream_position > expected[0] and header.stream_position not in expected:
                self._h264.lost()  # the drone encoded frames that never came: broken until the next IDR
            whole = header.stream_position + header.payload_size
            self._next_positions = (whole - header.header1_size - header.header2_size, whole)
            images = self._h264.decode(packet.payload, header.display_size)
            self._video.packets += 1
            self._video.last_s = received_s
            t_s = self.frame_time(packet.header.t_s, received_s)
            if t_s is None:
                self._stream_early_frames += len(images)
                continue
            frames += [Frame(t_s, image, packet.header.frame_number, camera, received_s) for image in images]
        self._video.drops = self._closed_stream_drops + self._stream_drops()
        return frames

    def frame_time(self, pave_t_s: float, received_s: float) -> float | None:
        """A PaVE timestamp on the clock of the navdata, and so of the IMU samples.

        ``None`` until navdata says which clock that is (with full navdata: until its time
        option arrives, not in the bootstrap packets before it; and again after a silence, until
        the next time option says whether the drone's clocks restarted: a rebooted drone's video
        is often back before its navdata): a frame on the wrong clock would poison whatever fuses
        frames with IMU samples.
        """
        nav_t = self._latest_nav_t
        if nav_t is None or (self._full_navdata and not (self._nav_has_time and self._timed_since_silence)):
            return None
        self._video_clock.observe(pave_t_s, received_s)
        if not self._nav_has_time:
            return self._video_clock.to_local(pave_t_s)  # demo navdata: all on the receive clock
        if abs(pave_t_s + self._epoch_s - nav_t) < SAME_CLOCK_S:
            return pave_t_s + self._epoch_s  # one clock: the simulator's, or a drone whose clocks agree
        return self._nav_clock.to_remote(self._video_clock.to_local(pave_t_s))

    def video_health(self, now_s: float, extra_drops: int = 0) -> ChannelHealth:
        """The video channel's counters; ``extra_drops``: frames a consumer dropped after decoding."""
        health = self._video.health(now_s)
        return dataclasses.replace(health, drops=health.drops + extra_drops)

    def _stream_drops(self) -> int:
        split, decoded = self._splitter.stats, self._h264.stats
        return (self._stream_early_frames + split.oversized + split.bad_headers + decoded.errors
                + decoded.skipped_after_error + decoded.skipped_after_loss)
