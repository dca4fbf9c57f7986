"""The UDP endpoint takes in every datagram waiting at each wake-up of the loop, on real sockets."""

from __future__ import annotations

import asyncio
import socket

import pytest

from gcs.link.udp import UdpEndpoint


def _run(coroutine) -> None:
    asyncio.run(asyncio.wait_for(coroutine, 10.0))


def _sender() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


async def _turns(n: int) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


def test_a_backlog_is_taken_in_at_one_wake_up():
    """100 datagrams waiting (a busy loop half a second behind a 200 Hz drone) are all in after one
    turn of the loop, in order; asyncio's datagram transport takes in one per turn."""

    async def main():
        got: list[bytes] = []
        endpoint = UdpEndpoint.open(lambda data, addr: got.append(data), local_addr=("127.0.0.1", 0))
        sender = _sender()
        transport_got: list[bytes] = []

        class Protocol(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                transport_got.append(data)

        transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
            Protocol, local_addr=("127.0.0.1", 0))
        try:
            for i in range(100):
                sender.sendto(i.to_bytes(2, "big"), endpoint.sockname)
                sender.sendto(i.to_bytes(2, "big"), transport.get_extra_info("sockname"))
            await _turns(2)
            assert [int.from_bytes(d, "big") for d in got] == list(range(100))
            assert len(transport_got) <= 3  # the behaviour that left the station's navdata 1.6 s behind
        finally:
            transport.close()
            sender.close()
            endpoint.close()

    _run(main())


def test_a_flood_gives_the_loop_back_between_batches_and_loses_nothing():
    async def main():
        got: list[bytes] = []
        endpoint = UdpEndpoint.open(lambda data, addr: got.append(data), local_addr=("127.0.0.1", 0),
                                    max_per_wake=16)
        sender = _sender()
        try:
            for _ in range(40):
                sender.sendto(b"x" * 8, endpoint.sockname)
            seen_between: list[int] = []

            async def other_work():
                await asyncio.sleep(0)
                seen_between.append(len(got))

            await asyncio.gather(other_work(), _turns(1))
            await _turns(4)
            assert seen_between and seen_between[0] <= 16  # other work ran between the batches
            assert len(got) == 40
        finally:
            sender.close()
            endpoint.close()

    _run(main())


def test_empty_oversized_and_hostile_datagrams_reach_the_handler_as_they_are():
    async def main():
        got: list[bytes] = []
        endpoint = UdpEndpoint.open(lambda data, addr: got.append(data), local_addr=("127.0.0.1", 0))
        sender = _sender()
        sender.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        try:
            for data in (b"", b"\xff" * 65507, bytes(range(256))):
                sender.sendto(data, endpoint.sockname)
            await _turns(3)
            assert [len(d) for d in got] == [0, 65507, 256]
        finally:
            sender.close()
            endpoint.close()

    _run(main())


def test_a_handler_that_closes_the_endpoint_ends_the_reading():
    async def main():
        got: list[bytes] = []
        endpoint: UdpEndpoint

        def on_datagram(data, addr):
            got.append(data)
            endpoint.close()

        endpoint = UdpEndpoint.open(on_datagram, local_addr=("127.0.0.1", 0))
        sender = _sender()
        try:
            for _ in range(5):
                sender.sendto(b"x", endpoint.sockname)
            await _turns(3)
            assert got == [b"x"]
            endpoint.close()  # twice is harmless
        finally:
            sender.close()

    _run(main())


def _closed_port() -> int:
    spare = _sender()
    port = spare.getsockname()[1]
    spare.close()  # nobody listens there now
    return port


def test_a_refused_send_only_endpoint_raises_oserror():
    """The AT socket: the drone not there refuses the datagrams (ICMP), which comes back as an
    OSError on a later send, for the caller to count as a drop."""

    async def main():
        endpoint = UdpEndpoint.open(remote_addr=("127.0.0.1", _closed_port()))
        try:
            with pytest.raises(OSError):
                for _ in range(10):
                    endpoint.sendto(b"AT*REF=1,290717696\r")
                    await asyncio.sleep(0.01)
        finally:
            endpoint.close()

    _run(main())


def test_a_reading_endpoint_reads_on_after_its_peer_refused():
    async def main():
        port = _closed_port()
        got: list[bytes] = []
        endpoint = UdpEndpoint.open(lambda data, addr: got.append(data), remote_addr=("127.0.0.1", port))
        try:
            for _ in range(5):
                endpoint.sendto(b"\x01\x00\x00\x00")  # wake-ups nobody hears: the refusals are read in
                await asyncio.sleep(0.01)
            peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            peer.bind(("127.0.0.1", port))
            try:
                peer.sendto(b"navdata", endpoint.sockname)
                for _ in range(100):
                    if got:
                        break
                    await asyncio.sleep(0.01)
                assert got == [b"navdata"]
            finally:
                peer.close()
        finally:
            endpoint.close()

    _run(main())


def test_a_bad_address_is_an_oserror():
    async def main():
        with pytest.raises(OSError):
            UdpEndpoint.open(local_addr=("192.0.2.1", 0))  # not an address of this machine

    _run(main())
