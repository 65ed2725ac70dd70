"""Header + buffer framing of rigfit.render/1: round trips, and every way a message is refused."""
import json

import numpy as np
import pytest
from rigfit_proto import protocol as P
from rigfit_proto.framing import (ProtocolError, ProtocolVersionError, decode, encode, frames_to_images,
                                  images_to_frames)
from rigfit_proto.framing import peek
from rigfit_proto.messages import (Disconnect, ErrorReply, Heartbeat, ImageMeta, MESSAGE_ADAPTER, Ready,
                                   RenderReply, RenderRequest, RigAck, RigChunk, RigFetch, RigPut, RigRef, Status)
from rigfit_proto.pose import BoneChannels, Pose

SHA = "ab" * 32


def _request(**overrides) -> dict:
    """A valid REQUEST header as a JSON-ready dict."""
    header = {"v": P.PROTOCOL, "type": P.REQUEST, "request_id": "r1", "rig": {"sha256": SHA},
              "poses": [{"bones": {"Chin": {"rotation_quaternion": [1, 0, 0, 0]}}}]}
    header.update(overrides)
    return header


def _raw(header: dict, *buffers: bytes) -> list[bytes]:
    return [json.dumps(header).encode(), *buffers]


def _images(n: int, h: int = 4, w: int = 5) -> list[np.ndarray]:
    return [np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3) + i for i in range(n)]  # (H, W, 3) each


MESSAGES = [
    Ready(worker_id="w1", rigs=[SHA], pid=123),
    Heartbeat(worker_id="w1"),
    RenderRequest(request_id="r1", rig=RigRef(sha256=SHA, path="/shared/rigs/kaiju"),
                  poses=[Pose(), Pose(bones={"Chin": BoneChannels(location=[0, 0.01, 0])},
                                  shape_keys={"Face/A": 0.4})]),
    ErrorReply(request_id="r1", code=P.UNKNOWN_BONE, message="no bone 'Chinn'"),
    ErrorReply(code=P.BAD_REQUEST, message="garbage"),
    Disconnect(reason="broker stopping"),
    ErrorReply(request_id="r2", code=P.BUSY, message="queue full", retry_after_s=0.25),
    RigFetch(rig=SHA, offset=0),
    RigAck(rig=SHA, received=10, complete=False),
    Status(workers=2, idle=1, queued=0, inflight=1, rigs=[SHA]),
]


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: m.type)
def test_round_trip_without_buffers(message):
    frames = encode(message)
    assert len(frames) == 1 and isinstance(frames[0], bytes)
    assert json.loads(frames[0])["v"] == P.PROTOCOL
    header, buffers = decode(frames)
    assert header == message and type(header) is type(message) and buffers == []


def test_every_message_type_is_covered():
    assert {m.type for m in MESSAGES} | {P.REPLY, P.RIG_CHUNK, P.RIG_PUT} == set(P.MESSAGE_TYPES)
    assert type(MESSAGE_ADAPTER.validate_json(encode(MESSAGES[0])[0])) is Ready


def test_reply_round_trip_with_images_is_zero_copy():
    images = _images(3)
    metas, buffers = images_to_frames(images)
    assert [m.shape for m in metas] == [(4, 5, 3)] * 3
    frames = encode(RenderReply(request_id="r1", images=metas), buffers)
    assert len(frames) == 4
    header, views = decode(frames)
    assert isinstance(header, RenderReply) and header.request_id == "r1"
    out = frames_to_images(header.images, views)
    for a, b in zip(images, out):
        assert b.shape == (4, 5, 3) and b.dtype == np.uint8
        np.testing.assert_array_equal(a, b)
        assert np.shares_memory(a, b)  # no copy from the engine's array to the decoded view


def test_non_contiguous_arrays_are_sent_in_c_order():
    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)[:, ::2]  # (4, 3, 3), strided
    metas, buffers = images_to_frames([img])
    header, views = decode(encode(RenderReply(request_id="r", images=metas), buffers))
    np.testing.assert_array_equal(frames_to_images(header.images, views)[0], img)


def test_decode_accepts_zmq_frames():
    zmq = pytest.importorskip("zmq")
    ctx = zmq.Context()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    try:
        a.bind("inproc://framing-test")
        b.connect("inproc://framing-test")
        images = _images(2, 64, 64)  # large enough for zmq to send without copying
        metas, buffers = images_to_frames(images)
        a.send_multipart(encode(RenderReply(request_id="z", images=metas), buffers), copy=False)
        assert b.poll(2000)
        header, views = decode(b.recv_multipart(copy=False))
        for a_img, b_img in zip(images, frames_to_images(header.images, views)):
            np.testing.assert_array_equal(a_img, b_img)
    finally:
        a.close(linger=0)
        b.close(linger=0)
        ctx.term()


def test_version_mismatch_is_checked_first_and_names_both_versions():
    # Everything else in this header is wrong too: the version must be what is reported.
    with pytest.raises(ProtocolVersionError) as info:
        decode(_raw({"v": "rigfit.render/0", "type": "nonsense", "request_id": "r9"}, b"junk"))
    err = info.value
    assert "rigfit.render/0" in str(err) and P.PROTOCOL in str(err) and "upgrade" in str(err)
    assert err.code == P.VERSION_MISMATCH and err.peer_version == "rigfit.render/0"
    assert err.request_id == "r9" and isinstance(err, ProtocolError)


@pytest.mark.parametrize("frames, words", [
    ([], "empty message"),
    ([b""], "frame 0 is empty"),
    ([b"not json"], "not UTF-8 JSON"),
    ([b"\xff\xfe{}"], "not UTF-8 JSON"),
    ([b"[1, 2]"], "JSON object"),
    ([b'{"type": "heartbeat", "worker_id": "w"}'], "no protocol version"),
])
def test_garbage_is_refused(frames, words):
    with pytest.raises(ProtocolError) as info:
        decode(frames)
    assert words in str(info.value) and info.value.code == P.BAD_REQUEST
    assert not isinstance(info.value, ProtocolVersionError)


def test_unknown_type_is_refused():
    with pytest.raises(ProtocolError, match="unknown message type 'render_please'.*request"):
        decode(_raw(_request(type="render_please")))


@pytest.mark.parametrize("missing", ["request_id", "rig", "poses"])
def test_missing_fields_are_named(missing):
    header = _request()
    del header[missing]
    with pytest.raises(ProtocolError) as info:
        decode(_raw(header))
    assert f"invalid request header: {missing}: Field required" in str(info.value)
    assert info.value.request_id == header.get("request_id")


def test_invalid_fields_are_named():
    cases = {
        "rig.sha256": _request(rig={"sha256": "abc"}),
        "poses: List should have at least 1 item": _request(poses=[]),
        "poses: List should have at most 256 items": _request(poses=[{}] * 257),
        "poses.0.bones.Chin.rotation_quaternion: rotation_quaternion must have 4 values (w, x, y, z), got 3":
            _request(poses=[{"bones": {"Chin": {"rotation_quaternion": [1, 0, 0]}}}]),
        "poses.1.bones.Jaw.location: location[0] is nan":
            _request(poses=[{}, {"bones": {"Jaw": {"location": [float("nan"), 0, 0]}}}]),
        "poses.0.shape_keys: shape key 'Face/A' is inf":
            _request(poses=[{"shape_keys": {"Face/A": float("inf")}}]),
        "poses.0.bonez": _request(poses=[{"bonez": {}}]),
    }
    for words, header in cases.items():
        frames = _raw(header)  # json.dumps writes NaN / Infinity, json.loads reads them back
        with pytest.raises(ProtocolError) as info:
            decode(frames)
        assert words in str(info.value), str(info.value)
        assert info.value.request_id == "r1" and info.value.code == P.BAD_REQUEST


def test_wrong_buffers_are_refused():
    reply = {"v": P.PROTOCOL, "type": P.REPLY, "request_id": "r1",
             "images": [{"shape": [2, 2, 3], "dtype": "uint8"}, {"shape": [2, 2, 3], "dtype": "uint8"}]}
    with pytest.raises(ProtocolError, match=r"describes 2 buffer\(s\) but the message carries 1"):
        decode(_raw(reply, bytes(12)))
    with pytest.raises(ProtocolError, match=r"buffer 1 has 11 bytes but images\[1\] \[2, 2, 3\] uint8 needs 12"):
        decode(_raw(reply, bytes(12), bytes(11)))
    with pytest.raises(ProtocolError, match=r"heartbeat header describes 0 buffer\(s\) but the message carries 1"):
        decode(_raw({"v": P.PROTOCOL, "type": P.HEARTBEAT, "worker_id": "w"}, b"x"))
    with pytest.raises(ProtocolError, match="images.0.dtype"):
        decode(_raw({**reply, "images": [{"shape": [2, 2, 3], "dtype": "float32"}]}, bytes(48)))
    with pytest.raises(ProtocolError, match="images.0.shape.2"):
        decode(_raw({**reply, "images": [{"shape": [2, 2, 0], "dtype": "uint8"}]}, b""))
    decode(_raw(reply, bytes(12), bytearray(12)))  # the right sizes pass


def test_encode_refuses_buffers_that_do_not_match_the_header():
    metas, buffers = images_to_frames(_images(2))
    with pytest.raises(ProtocolError, match="describes 2 buffer"):
        encode(RenderReply(request_id="r", images=metas), buffers[:1])
    with pytest.raises(ProtocolError, match="needs 60"):
        encode(RenderReply(request_id="r", images=metas), [buffers[0], b"short"])
    with pytest.raises(ProtocolError, match="carries 1"):
        encode(Heartbeat(worker_id="w"), [b"x"])


def test_images_to_frames_refuses_non_images():
    with pytest.raises(ValueError, match="image 0 must be an"):
        images_to_frames([np.zeros((4, 4, 3), np.float32)])
    with pytest.raises(ValueError, match="image 1 must be an"):
        images_to_frames([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint8)])
    with pytest.raises(ValueError, match="got list"):
        images_to_frames([[1, 2, 3]])


def test_frames_to_images_checks_sizes():
    metas = [ImageMeta(shape=(2, 2, 3))]
    with pytest.raises(ProtocolError, match="1 image"):
        frames_to_images(metas, [])
    with pytest.raises(ProtocolError, match="needs 12"):
        frames_to_images(metas, [b"123"])
    img = frames_to_images(metas, [bytes(range(12))])[0]
    assert img.shape == (2, 2, 3) and img[1, 1, 2] == 11


def test_headers_tolerate_added_optional_fields():
    header, _ = decode(_raw({"v": P.PROTOCOL, "type": P.HEARTBEAT, "worker_id": "w", "load": 0.5}))
    assert header == Heartbeat(worker_id="w")


@pytest.mark.parametrize("model", [RigChunk, RigPut])
def test_rig_chunks_carry_exactly_their_bytes(model):
    data = bytes(range(200)) * 5
    frames = encode(model(rig=SHA, offset=1000, size=len(data), total=5000), [data])
    header, buffers = decode(frames)
    assert header.offset == 1000 and bytes(buffers[0]) == data
    with pytest.raises(ProtocolError, match="needs 1000"):
        decode([frames[0], data[:-1]])
    with pytest.raises(ProtocolError, match="1 buffer"):
        decode([frames[0]])


def test_peek_checks_version_and_type_only():
    raw = peek(_raw(_request(poses="not checked by peek")))
    assert raw["request_id"] == "r1" and raw["rig"]["sha256"] == SHA
    with pytest.raises(ProtocolVersionError):
        peek(_raw(_request(v="rigfit.render/0")))
    with pytest.raises(ProtocolError, match="unknown message type"):
        peek(_raw(_request(type="launch")))
    with pytest.raises(ProtocolError, match="JSON"):
        peek([b"\xff{"])
