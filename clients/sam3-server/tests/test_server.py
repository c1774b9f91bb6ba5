"""The SAM3 server against a fake processor, over real gRPC on 127.0.0.1:0."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from sam3_server import rle
from sam3_server.server import serve
from sam3_server.stubs import observation_pb2, segmenter_pb2, segmenter_pb2_grpc

W, H = 32, 24


class FakeProcessor:
    """Quacks like sam3's Sam3Processor: two cups and a table."""

    def __init__(self) -> None:
        self.images = 0
        self.prompts: list[str] = []

    def set_image(self, image):
        assert image.shape == (H, W, 3)
        self.images += 1
        return {"image": image}

    def set_text_prompt(self, prompt, state):
        assert "image" in state
        self.prompts.append(prompt)
        objects = {"cup": [((2, 3, 8, 10), 0.9), ((20, 4, 26, 12), 0.6)], "table": [((0, 14, 32, 24), 0.8)]}
        found = objects.get(prompt, [])
        masks = np.zeros((len(found), 1, H, W), dtype=bool)
        boxes = np.zeros((len(found), 4))
        scores = np.zeros(len(found))
        for i, ((x0, y0, x1, y1), s) in enumerate(found):
            masks[i, 0, y0:y1, x0:x1] = True
            boxes[i] = (x0, y0, x1, y1)
            scores[i] = s
        return {"masks": masks, "boxes": boxes, "scores": scores}


@pytest.fixture()
def client():
    proc = FakeProcessor()
    server, port = serve(proc, "127.0.0.1:0", default_threshold=0.5)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield segmenter_pb2_grpc.SegmenterServiceStub(channel), proc
    channel.close()
    server.stop(grace=None)


def image() -> observation_pb2.Image:
    return observation_pb2.Image(width=W, height=H, encoding=observation_pb2.IMAGE_ENCODING_RGB8, data=bytes(W * H * 3))


def test_rle_round_trip():
    rng = np.random.default_rng(1)
    for m in [rng.random((5, 7)) > 0.5, np.ones((3, 4), bool), np.zeros((3, 4), bool)]:
        counts = rle.encode(m)
        assert sum(counts) == m.size
        assert np.array_equal(rle.decode(counts, m.shape[1], m.shape[0]), m)
    assert rle.encode(np.array([[True, False]])) == [0, 1, 1]
    with pytest.raises(ValueError):
        rle.decode([1, 2], 2, 2)


def test_one_encode_per_frame_and_results_in_phrase_order(client):
    stub, proc = client
    resp = stub.Segment(segmenter_pb2.SegmentRequest(image=image(), phrases=["table", "cup", "unicorn"]))
    assert proc.images == 1 and proc.prompts == ["table", "cup", "unicorn"]
    assert [r.phrase for r in resp.results] == ["table", "cup", "unicorn"]
    cup = resp.results[1]
    assert [round(c.score, 3) for c in cup.candidates] == [0.9, 0.6]
    m = rle.decode(list(cup.candidates[0].mask.counts), W, H)
    assert m.sum() == 6 * 7 and m[3, 2] and not m[2, 2]
    assert (cup.candidates[0].box.x0, cup.candidates[0].box.y1) == (2, 10)
    assert len(resp.results[2].candidates) == 0


def test_threshold_default_and_per_request(client):
    stub, _ = client
    resp = stub.Segment(segmenter_pb2.SegmentRequest(image=image(), phrases=["cup"], score_threshold=0.7))
    assert len(resp.results[0].candidates) == 1
    resp = stub.Segment(segmenter_pb2.SegmentRequest(image=image(), phrases=["cup"], score_threshold=0.55))
    assert len(resp.results[0].candidates) == 2


@pytest.mark.parametrize(
    "request_kwargs, field",
    [
        ({"phrases": ["cup"]}, "image"),
        ({"image": image(), "phrases": []}, "phrases"),
        ({"image": image(), "phrases": ["cup", " "]}, "phrases[1]"),
        ({"image": image(), "phrases": ["cup"], "score_threshold": 2.0}, "score_threshold"),
        ({"image": observation_pb2.Image(width=W, height=H, encoding=1, data=b"x"), "phrases": ["cup"]}, "image.data"),
        ({"image": observation_pb2.Image(width=W, height=H, encoding=2, data=b"x"), "phrases": ["cup"]}, "image.encoding"),
    ],
)
def test_bad_input_is_invalid_argument_naming_the_field(client, request_kwargs, field):
    stub, proc = client
    with pytest.raises(grpc.RpcError) as e:
        stub.Segment(segmenter_pb2.SegmentRequest(**request_kwargs))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert f"`{field}`" in e.value.details()
    assert proc.images == 0
