"""SegmenterService on SAM3: encode each frame once, prompt once per phrase.

The processor is any object with the official `sam3.model.sam3_image_processor.Sam3Processor`
interface:

    state = processor.set_image(image)                       # once per frame
    out = processor.set_text_prompt(prompt="mug", state=state)
    out["masks"]   # bool [N, 1, H, W] at image size
    out["boxes"]   # [N, 4] xyxy pixels
    out["scores"]  # [N]

Tensors (torch or numpy) are converted with `.cpu()`/`numpy()` when present,
so tests can inject a fake processor working on numpy arrays.
"""

from __future__ import annotations

import argparse
import io
import logging
import threading
from concurrent import futures
from typing import Any

import grpc
import numpy as np

from . import rle
from .stubs import observation_pb2, segmenter_pb2, segmenter_pb2_grpc, workspace_pb2

log = logging.getLogger("cybo.sam3")

RGB8 = observation_pb2.IMAGE_ENCODING_RGB8
JPEG = observation_pb2.IMAGE_ENCODING_JPEG
PNG = observation_pb2.IMAGE_ENCODING_PNG


class BadRequest(ValueError):
    """A request field is malformed; `field` is its path."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"invalid `{field}`: {reason}")
        self.field = field


def to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach()
    if hasattr(x, "cpu"):
        x = x.cpu()
    if hasattr(x, "numpy"):
        x = x.numpy()
    return np.asarray(x)


def decode_image(img: Any) -> np.ndarray:
    """The request image as an H×W×3 uint8 array."""
    if img is None or (img.width == 0 and img.height == 0 and not img.data):
        raise BadRequest("image", "is required")
    if img.encoding == RGB8:
        if img.width == 0 or img.height == 0:
            raise BadRequest("image.width", "image is empty")
        n = img.width * img.height * 3
        if len(img.data) != n:
            raise BadRequest("image.data", f"{len(img.data)} bytes, expected {n} for {img.width}x{img.height} RGB8")
        return np.frombuffer(img.data, dtype=np.uint8).reshape(img.height, img.width, 3)
    if img.encoding in (JPEG, PNG):
        if not img.data:
            raise BadRequest("image.data", "is empty")
        try:
            from PIL import Image  # optional: only encoded images need it
        except ImportError as e:
            raise BadRequest("image.encoding", "JPEG/PNG need Pillow on the server; send RGB8") from e
        try:
            return np.asarray(Image.open(io.BytesIO(img.data)).convert("RGB"))
        except Exception as e:  # noqa: BLE001 - any decode failure is the caller's image
            raise BadRequest("image.data", f"cannot decode: {e}") from e
    raise BadRequest("image.encoding", f"unsupported encoding {img.encoding}, expected RGB8, JPEG or PNG")


class Sam3Segmenter(segmenter_pb2_grpc.SegmenterServiceServicer):
    """The servicer. `to_model_image` turns the H×W×3 array into what
    `processor.set_image` takes (a PIL image for the real processor)."""

    def __init__(self, processor: Any, default_threshold: float = 0.5, to_model_image: Any = None) -> None:
        self.processor = processor
        self.default_threshold = default_threshold
        self.to_model_image = to_model_image or (lambda a: a)
        self._lock = threading.Lock()  # one GPU: one frame at a time

    def segment(self, request: Any) -> Any:
        if len(request.phrases) == 0:
            raise BadRequest("phrases", "at least one phrase is required")
        for i, p in enumerate(request.phrases):
            if not p.strip():
                raise BadRequest(f"phrases[{i}]", "is empty")
        th = request.score_threshold
        if not (0.0 <= th <= 1.0):
            raise BadRequest("score_threshold", f"must be in [0, 1], got {th}")
        threshold = th if th > 0.0 else self.default_threshold
        image = decode_image(request.image if request.HasField("image") else None)
        height, width = image.shape[:2]
        response = segmenter_pb2.SegmentResponse()
        with self._lock:
            state = self.processor.set_image(self.to_model_image(image))
            for phrase in request.phrases:
                out = self.processor.set_text_prompt(prompt=phrase, state=state)
                result = response.results.add(phrase=phrase)
                masks = to_numpy(out["masks"]).astype(bool)
                boxes = to_numpy(out["boxes"]).astype(float).reshape(-1, 4)
                scores = to_numpy(out["scores"]).astype(float).reshape(-1)
                if masks.ndim == 4:
                    masks = masks[:, 0]
                order = np.argsort(-scores, kind="stable")
                for k in order:
                    score = float(scores[k])
                    if score < threshold:
                        continue
                    m = masks[k]
                    if m.shape != (height, width):
                        raise RuntimeError(f"mask {k} of {phrase!r} is {m.shape}, image is {(height, width)}")
                    c = result.candidates.add(score=score)
                    c.mask.CopyFrom(workspace_pb2.RleMask(width=width, height=height, counts=rle.encode(m)))
                    x0, y0, x1, y1 = boxes[k]
                    getattr(c, "box").CopyFrom(segmenter_pb2.BoxXyxy(x0=x0, y0=y0, x1=x1, y1=y1))
        return response

    def Segment(self, request: Any, context: grpc.ServicerContext) -> Any:  # noqa: N802 - gRPC name
        try:
            return self.segment(request)
        except BadRequest as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except Exception:  # noqa: BLE001 - logged once, never sent to the client
            log.exception("segment failed")
            context.abort(grpc.StatusCode.INTERNAL, "internal error; details are in the server log")


def serve(processor: Any, listen: str = "127.0.0.1:50070", default_threshold: float = 0.5,
          to_model_image: Any = None, max_workers: int = 4) -> tuple[grpc.Server, int]:
    """Starts a server; returns it and the bound port (`listen` may end in `:0`)."""
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers),
        options=[("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)],
    )
    segmenter_pb2_grpc.add_SegmenterServiceServicer_to_server(
        Sam3Segmenter(processor, default_threshold, to_model_image), server
    )
    port = server.add_insecure_port(listen)
    if port == 0:
        raise RuntimeError(f"cannot listen on {listen}")
    server.start()
    return server, port


def build_processor(checkpoint: str, device: str, resolution: int, threshold: float) -> Any:
    """The official SAM3 image model and processor (weights from a local file)."""
    from sam3.model.sam3_image_processor import Sam3Processor
    from sam3.model_builder import build_sam3_image_model

    model = build_sam3_image_model(checkpoint_path=checkpoint, load_from_HF=False, device=device)
    return Sam3Processor(model, resolution=resolution, confidence_threshold=threshold)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="path of sam3.pt (never downloaded by this server)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--listen", default="127.0.0.1:50070")
    ap.add_argument("--resolution", type=int, default=1008)
    ap.add_argument("--threshold", type=float, default=0.5, help="default score threshold")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    from PIL import Image

    processor = build_processor(args.checkpoint, args.device, args.resolution, args.threshold)
    server, port = serve(processor, args.listen, args.threshold, to_model_image=Image.fromarray)
    log.info("serving cybo.v1.SegmenterService on port %d", port)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
