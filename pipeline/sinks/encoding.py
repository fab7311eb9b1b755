"""A result's rectified left image → its encoding (a JPEG, or one sample of a video stream), made
once and read by every sink that logs it.

The writing thread drives one `ImageEncoder` (`encode(result, key=...)` before the sinks write) and
the rerun and MCAP sinks read the same bytes from it (`frame(result)`), so a frame is never encoded
twice however many sinks log it. A sink used on its own makes its own encoder, which then encodes
on the sink's first read.

Video (`codec` "av1" or "h264", through PyAV's FFmpeg): one sample per frame, no B-frames and no
look-ahead, so each frame's sample comes out with the frame and lands on the frame's time in
every viewer. A key frame — which decodes on its own, with the stream's headers in-band — comes
every `key_interval_s` of stream time (so seeking and a viewer joining late wait at most that
long) and whenever a sink asks for one (the first frame of every file, so a rolled part opens on
its own). Settings chosen by measurement on 720p frames, see docs/outputs.md.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import cv2
import numpy as np

from pipeline.core.config import IMAGE_CODECS
from pipeline.core.errors import ConfigError, OutputError
from pipeline.core.kernels import KERNELS
from pipeline.core.types import FrameResult

JPEG = "jpeg"
AV1 = "av1"
H264 = "h264"
KEY_INTERVAL_S = 2.0
ENCODER_KERNEL = "video encode"  # the kernel meter's name for the video encoder's CPU


@dataclass(frozen=True, slots=True)
class VideoSettings:
    """One FFmpeg encoder and its options; `quality` is its constant-quality setting (crf)."""

    encoder: str
    quality: int
    options: tuple[tuple[str, str], ...]


# Measured on the bundled sample's rectified left frames at 1280x720 (docs/outputs.md): SVT-AV1 at
# preset 12 costs less CPU than x264 at veryfast for the same size; at crf 46 it gives 37.4 dB PSNR
# (35.8 the lowest frame) at 2.6 KB a frame, x264 at crf 28 38 dB at 3.4 KB. Low delay in both:
# one sample out per frame in.
VIDEO: dict[str, VideoSettings] = {
    AV1: VideoSettings("libsvtav1", 46, (("preset", "12"), ("svtav1-params", "lp=1:pred-struct=1:lookahead=0"))),
    H264: VideoSettings("libx264", 28, (("preset", "veryfast"), ("tune", "zerolatency"))),
}


@dataclass(frozen=True, slots=True, eq=False)
class EncodedFrame:
    """One image as a sink logs it: `codec` names the format of `data` ("jpeg", or a video codec's
    sample: AV1 low-overhead OBUs, H.264 Annex B); `key` is True when the frame decodes on its own
    (every JPEG; a video's key frames, which carry the stream's headers)."""

    index: int
    timestamp_ns: int
    codec: str
    data: bytes
    key: bool = True

    @property
    def is_video(self) -> bool:
        return self.codec != JPEG


def encode_jpeg(image_bgr: np.ndarray, quality: int) -> bytes:
    """HxWx3 BGR uint8 → JPEG bytes (cv2 encodes from BGR, so the colours need no conversion)."""
    ok, buf = KERNELS.timed("jpeg", cv2.imencode, ".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OutputError(f"JPEG encoding failed: expected a BGR uint8 image, got shape {image_bgr.shape}")
    return buf.tobytes()


class _VideoEncoder:
    """HxWx3 BGR uint8 frames → one video sample each (bytes, is-key), on the calling thread."""

    def __init__(self, codec: str, width: int, height: int, quality: int) -> None:
        import av  # only when video is asked for: PyAV loads FFmpeg

        settings = VIDEO[codec]
        # SVT-AV1 prints its configuration to stderr unless told otherwise (read when it starts)
        os.environ.setdefault("SVT_LOG", "1")
        if width % 2 or height % 2:
            raise OutputError(f"{codec} video needs an even frame size (4:2:0), got {width}x{height}")
        try:
            context: Any = av.CodecContext.create(settings.encoder, "w")
        except (av.FFmpegError, ValueError) as e:
            raise OutputError(f"cannot start the {codec} video encoder {settings.encoder}: {e}") from e
        context.width, context.height, context.pix_fmt = width, height, "yuv420p"
        context.time_base = Fraction(1, 30)  # nominal: pts count frames; rate control is constant-quality
        context.framerate = Fraction(30, 1)
        context.max_b_frames = 0  # rerun's VideoStream does not decode B-frames
        context.gop_size = 1 << 30  # key frames only where `encode` forces them
        context.thread_count = 1  # on the writing thread, beside the pipeline's: its CPU is this thread's
        context.options = {**dict(settings.options), "crf": str(quality)}
        self._av, self._context, self._pts = av, context, 0
        self.size = (width, height)

    def encode(self, image_bgr: np.ndarray, key: bool) -> tuple[bytes, bool]:
        av = self._av
        i420 = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2YUV_I420)  # BT.601 limited range, what decoders assume
        frame = av.VideoFrame.from_ndarray(i420, format="yuv420p")
        frame.pts = self._pts
        self._pts += 1
        if key:
            frame.pict_type = av.video.frame.PictureType.I  # an IDR/key frame: closed GOPs
        packets = self._context.encode(frame)
        if not packets:
            raise OutputError(f"the {self._context.name} encoder held a frame back (expected no delay)")
        return b"".join(bytes(p) for p in packets), any(p.is_keyframe for p in packets)

    def close(self) -> None:
        try:
            self._context.encode(None)  # end of stream: the encoder releases its threads
        except self._av.FFmpegError:
            pass


class ImageEncoder:
    """Encodes the image of every `image_every`-th result (by index) once, for all sinks.

    `codec`: "av1" (default), "h264" or "jpeg"; `video_quality` the video encoder's crf (None: the
    measured default, `VIDEO[codec].quality`); `jpeg_quality` also sets the disparity view's JPEG.
    """

    def __init__(
        self,
        *,
        codec: str = JPEG,
        image_every: int = 1,
        jpeg_quality: int = 80,
        video_quality: int | None = None,
        key_interval_s: float = KEY_INTERVAL_S,
    ) -> None:
        if codec not in IMAGE_CODECS:
            raise ConfigError(f"image codec: expected one of {', '.join(IMAGE_CODECS)}, got {codec!r}")
        if isinstance(image_every, bool) or not isinstance(image_every, int) or image_every < 1:
            raise ConfigError(f"image_every must be an integer >= 1, got {image_every!r}")
        if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int) or not 1 <= jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be an integer in 1..100, got {jpeg_quality!r}")
        if video_quality is not None and not (isinstance(video_quality, int) and 0 <= video_quality <= 63):
            raise ConfigError(f"video_quality must be an integer crf in 0..63, got {video_quality!r}")
        if not key_interval_s > 0:
            raise ConfigError(f"key_interval_s must be positive, got {key_interval_s!r}")
        self.codec = codec
        self.image_every = image_every
        self.jpeg_quality = jpeg_quality
        self.video_quality = (
            video_quality if video_quality is not None else VIDEO[codec].quality if codec in VIDEO else 0
        )
        self.key_interval_ns = int(round(key_interval_s * 1e9))
        self._video: _VideoEncoder | None = None
        self._last: EncodedFrame | None = None
        self._last_key_ns: int | None = None

    @property
    def is_video(self) -> bool:
        return self.codec != JPEG

    def wants(self, index: int) -> bool:
        """Whether the result with this index carries an image to the sinks."""
        return index % self.image_every == 0

    def encode(self, result: FrameResult, *, key: bool = False) -> EncodedFrame | None:
        """Encode `result`'s image (None on frames without one); `key` asks for a video key frame.
        The writing thread calls this once per result before the sinks write it."""
        if not self.wants(result.index):
            return None
        last = self._last
        if last is not None and last.index == result.index and last.timestamp_ns == result.timestamp_ns:
            return last
        if self.codec == JPEG:
            frame = EncodedFrame(result.index, result.timestamp_ns, JPEG, encode_jpeg(result.image, self.jpeg_quality))
        else:
            frame = self._encode_video(result, key)
        self._last = frame
        return frame

    def frame(self, result: FrameResult, *, key: bool = False) -> EncodedFrame | None:
        """The encoding of `result`'s image for a sink to log (None on frames without one). A sink
        whose output starts here passes `key=True`: a frame the writing thread encoded already was
        encoded as a key frame when any sink needed one (`pipeline.sinks.base.needs_key_frame`)."""
        return self.encode(result, key=key)

    def prepare(self, width: int, height: int) -> None:
        """Start the video encoder for frames of this size now (loading FFmpeg takes ~0.4 s), so the
        first frames of a live run do not wait for it on the writing thread."""
        if self.is_video and self._video is None:
            self._video = _VideoEncoder(self.codec, width, height, self.video_quality)

    def _encode_video(self, result: FrameResult, key: bool) -> EncodedFrame:
        image = result.image
        height, width = image.shape[:2]
        video = self._video
        if video is None:
            video = self._video = _VideoEncoder(self.codec, width, height, self.video_quality)
        elif video.size != (width, height):
            raise OutputError(f"video frames changed size: {video.size[0]}x{video.size[1]}, then {width}x{height}")
        t_ns = int(result.timestamp_ns)
        last_key = self._last_key_ns
        due = last_key is None or t_ns < last_key or t_ns - last_key >= self.key_interval_ns
        data, is_key = KERNELS.timed(ENCODER_KERNEL, video.encode, image, key or due)
        if is_key:
            self._last_key_ns = t_ns
        return EncodedFrame(result.index, t_ns, self.codec, data, is_key)

    def close(self) -> None:
        """End the video stream (safe to call twice; a JPEG encoder holds nothing)."""
        video, self._video = self._video, None
        if video is not None:
            video.close()
