#!/usr/bin/env python3
"""A Python consumer of the GOUSM disparity service, on iceoryx2's own Python bindings.

Subscribes to ``{prefix}/gousm/v2/disparity`` (what ``gousm run`` publishes) and reads each
sample's disparity, occlusion mask, confidence and depth in place in shared memory, without a
copy. Needs the PyPI package ``iceoryx2`` in the version of the Rust crate (0.10.0); numpy is
optional (``DisparityFrame.disparity_numpy``).

The wire layout (``ipc/src/layout.rs`` and ``ipc/README.md``, layout version 2):

- user header ``gousm::DisparityHeader::v2``, 120 bytes, see ``DisparityHeader``;
- payload: a slice of ``gousm::Bytes64`` (64 plain bytes, 64-byte aligned), sections at 64-byte
  boundaries: f16 disparity bits, u8 occlusion mask, u8 confidence (255 = most confident), and
  with flag ``HAS_DEPTH`` f32 depth in metres.

ctypes cannot state a 64-byte alignment, so the payload's type detail is set by hand
(``_payload_type_detail``): the service would otherwise refuse the subscriber as a type mismatch.

As a program it prints one line per frame::

    frame id=ID width=W height=H stage=S flags=F disp_fnv=HEX conf_fnv=HEX disp_at=D conf_at=C

(FNV-1a 64 checksums of the disparity and confidence sections, and both values at ``--at X,Y``)
and stops after ``--frames`` frames or ``--timeout-s`` seconds without one (exit 1).
"""

import argparse
import ctypes
import struct
import sys
import time

import iceoryx2 as iox2

LAYOUT_VERSION = 2
DISPARITY_MAGIC = int.from_bytes(b"GSD1", "little")
HAS_DEPTH = 1
HAS_MASK = 2
HAS_CONFIDENCE = 4
ALIGN = 64

# The service's buffer counts: every process opening it must use the same (`Qos::disparity`).
QOS = dict(
    max_publishers=2,
    max_subscribers=4,
    max_nodes=16,
    subscriber_buffer=2,
    subscriber_borrowed=2,
    history=0,
)


class DisparityHeader(ctypes.Structure):
    """``gousm::DisparityHeader::v2``: the user header of every disparity sample."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("source_frame_id", ctypes.c_uint64),
        ("capture_time_ns", ctypes.c_uint64),
        ("stage_done_ns", ctypes.c_uint64 * 8),
        ("anytime_stage", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("focal_px", ctypes.c_float),
        ("baseline_m", ctypes.c_float),
        ("cx", ctypes.c_float),
        ("cy", ctypes.c_float),
    ]

    @staticmethod
    def type_name() -> str:
        return "gousm::DisparityHeader::v2"


class Bytes64(ctypes.Structure):
    """``gousm::Bytes64``: the payload element (its 64-byte alignment is set by hand)."""

    _fields_ = [("b", ctypes.c_uint8 * 64)]

    @staticmethod
    def type_name() -> str:
        return "gousm::Bytes64"


def _align(x: int) -> int:
    return (x + ALIGN - 1) // ALIGN * ALIGN


class Layout:
    """Byte offsets of the payload's sections for a ``width x height`` map."""

    def __init__(self, width: int, height: int, with_depth: bool) -> None:
        n = width * height
        self.pixels = n
        self.mask = _align(2 * n)
        self.confidence = _align(self.mask + n)
        self.depth = _align(self.confidence + n) if with_depth else None
        self.payload_bytes = self.depth + 4 * n if with_depth else self.confidence + n


class Malformed(ValueError):
    """A sample this consumer cannot read (another layout version, a truncated payload)."""


class DisparityFrame:
    """One received sample, read in place; keeps the sample (and so its memory) alive."""

    def __init__(self, sample) -> None:
        self._sample = sample
        h = sample.user_header().contents
        if h.magic != DISPARITY_MAGIC:
            raise Malformed(f"bad magic {h.magic:#010x}")
        if h.layout_version != LAYOUT_VERSION:
            raise Malformed(f"layout version {h.layout_version}, expected {LAYOUT_VERSION}")
        self.header = h
        self.width, self.height = h.width, h.height
        self.layout = Layout(h.width, h.height, bool(h.flags & HAS_DEPTH))
        # The header counts Bytes64 elements (the binding's `payload().len()` counts bytes of
        # the element type it was given, which ctypes cannot make 64 wide and aligned).
        size = sample.header.number_of_elements * 64
        if _align(self.layout.payload_bytes) != size:
            raise Malformed(
                f"payload {size} bytes, header {h.width}x{h.height} needs {self.layout.payload_bytes}"
            )
        self._bytes = memoryview((ctypes.c_uint8 * size).from_address(sample.payload_ptr)).cast("B")

    @property
    def frame_id(self) -> int:
        return self.header.source_frame_id

    def disparity_bits(self) -> memoryview:
        """The disparity as IEEE half-float bits (u16), in place."""
        return self._bytes[: 2 * self.layout.pixels].cast("H")

    def disparity_at(self, x: int, y: int) -> float:
        """Disparity (pixels) at (x, y); 0 = no value."""
        return struct.unpack_from("<e", self._bytes, 2 * (y * self.width + x))[0]

    def disparity_numpy(self):
        """The disparity as a numpy float16 array of shape (height, width), in place."""
        import numpy as np

        a = np.frombuffer(self._bytes, dtype="<f2", count=self.layout.pixels)
        return a.reshape(self.height, self.width)

    def mask(self) -> memoryview:
        """Occlusion mask, 1 = occluded (all 0 unless flags has HAS_MASK), in place."""
        o = self.layout.mask
        return self._bytes[o : o + self.layout.pixels]

    def confidence(self):
        """Confidence bytes, round(255 c), 255 = most confident, in place; None without one."""
        if not self.header.flags & HAS_CONFIDENCE:
            return None
        o = self.layout.confidence
        return self._bytes[o : o + self.layout.pixels]

    def depth(self):
        """Depth in metres (f32), in place; None without the depth section."""
        if self.layout.depth is None:
            return None
        o = self.layout.depth
        return self._bytes[o : o + 4 * self.layout.pixels].cast("f")


def _payload_type_detail():
    return (
        iox2.TypeDetail.new()
        .type_variant(iox2.TypeVariant.Dynamic)
        .type_name(iox2.TypeName.new(Bytes64.type_name()))
        .size(64)
        .alignment(64)
    )


def open_subscriber(node, prefix: str):
    """Opens (or creates, when the runtime is not up yet) the disparity service under `prefix`
    and returns a subscriber on it."""
    prefix = prefix.rstrip("/")
    name = f"{prefix}/gousm/v{LAYOUT_VERSION}/disparity" if prefix else f"gousm/v{LAYOUT_VERSION}/disparity"
    builder = node.service_builder(iox2.ServiceName.new(name)).publish_subscribe(iox2.Slice[Bytes64])
    # Called outside a class body, so Python does not mangle the name.
    builder = builder.__payload_type_details(_payload_type_detail())
    service = (
        builder.user_header(DisparityHeader)
        .enable_safe_overflow(True)
        .history_size(QOS["history"])
        .subscriber_max_buffer_size(QOS["subscriber_buffer"])
        .subscriber_max_borrowed_samples(QOS["subscriber_borrowed"])
        .max_publishers(QOS["max_publishers"])
        .max_subscribers(QOS["max_subscribers"])
        .max_nodes(QOS["max_nodes"])
        .open_or_create()
    )
    return service.subscriber_builder().create()


def fnv1a(data) -> int:
    """FNV-1a 64 of the bytes (the checksum `gousm_ipc::checksum` computes)."""
    h = 0xCBF29CE484222325
    for b in bytes(data):
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def describe(f: DisparityFrame, at) -> str:
    conf = f.confidence()
    x, y = at
    return (
        f"frame id={f.frame_id} width={f.width} height={f.height} stage={f.header.anytime_stage} "
        f"flags={f.header.flags} disp_fnv={fnv1a(f.disparity_bits().cast('B')):016x} "
        f"conf_fnv={fnv1a(conf) if conf is not None else 0:016x} "
        f"disp_at={f.disparity_at(x, y)} conf_at={conf[y * f.width + x] if conf is not None else -1}"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--service-prefix", default="")
    p.add_argument("--frames", type=int, default=0, help="stop after N frames (0: never)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="give up after this long without a frame")
    p.add_argument("--at", default="0,0", help="pixel X,Y whose values are printed")
    a = p.parse_args(argv)
    try:
        at = tuple(int(v) for v in a.at.split(","))
        if len(at) != 2:
            raise ValueError
    except ValueError:
        print(f"gousm_disparity: --at {a.at!r}: expected X,Y", file=sys.stderr)
        return 2
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    sub = open_subscriber(node, a.service_prefix)
    print("ready", flush=True)
    seen, last = 0, time.monotonic()
    while a.frames == 0 or seen < a.frames:
        sample = sub.receive()
        if sample is None:
            if time.monotonic() - last > a.timeout_s:
                print(f"gousm_disparity: no disparity for {a.timeout_s} s", file=sys.stderr)
                return 1
            time.sleep(0.002)
            continue
        last = time.monotonic()
        try:
            f = DisparityFrame(sample)
        except Malformed as e:
            print(f"gousm_disparity: rejected sample: {e}", file=sys.stderr)
            continue
        if not (0 <= at[0] < f.width and 0 <= at[1] < f.height):
            print(f"gousm_disparity: --at {a.at}: outside the {f.width}x{f.height} map", file=sys.stderr)
            return 2
        print(describe(f, at), flush=True)
        seen += 1
        del f, sample
    return 0


if __name__ == "__main__":
    sys.exit(main())
