"""Reading :class:`~grape_yield_ros.core.types.Frame` objects from sensor bags.

A bag is a rosbag2 directory (``metadata.yaml`` + ``.mcap``) or a bare ``.mcap`` file
(contract section 1), in either sensor profile (``note10``, ``azure_kinect``, told
apart by the depth topic, see :mod:`.profiles`).

How it reads
------------
* Intact bags go through the rosbags reader (one code path for directory and bare
  file): messages in log-time order, streamed chunk by chunk (a 12 MP-per-frame bag is
  never loaded whole).
* A bag whose index cannot be opened (truncated: no footer/summary) is read linearly,
  record by record, with the ``mcap`` stream reader. Either way, at the first
  damage (truncated record, checksum mismatch, undecodable message) every frame
  already read is still paired and yielded, then :class:`~grape_yield_ros.errors.BagError`
  naming the file is raised (also kept in :attr:`FrameReader.error`).

Pairing
-------
Colour and depth are paired by header stamp (nearest, within
``IngestParams.pair_tolerance_ms``), streaming, with a small buffer (see
:class:`~grape_yield_ros.core.pairing.StampPairer`); messages without a partner are counted in
:attr:`FrameReader.stats`, never fatal. The pairing, decoding and calibration are
:class:`~.assembler.FrameAssembler`'s, shared with the live nodes. The confidence (note10 mono8) or IR (azure
mono16) image belongs to the depth image with the same stamp. A zero header stamp (a
driver that never set it) falls back to the message's log time. Depth is decoded
eagerly to float32 metres; JPEG colour is kept compressed (``Frame.color_compressed``,
decoded lazily by ``Frame.color_image``); raw colour is converted to BGR.

Calibration
-----------
From the bag (first colour and depth CameraInfo + the chain of ``/tf_static``
transforms joining the depth and colour frames: a direct parent-child pair or
both under a common parent), unless a calibration (a
:class:`~grape_yield_ros.core.types.Calibration` or the path of a calibration YAML)
is given, which then wins. Missing camera_info or no tf chain raises
:class:`~grape_yield_ros.errors.CalibrationError` - never a silent default.
"""

from __future__ import annotations

import collections
import logging
from pathlib import Path
from typing import Any, Iterator


from ..core.params import IngestParams
from ..errors import BagError, CalibrationError
from ..messages import profiles as P
from ..messages.assembler import CalibrationCollector, FrameAssembler

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------------
# message sources
# ------------------------------------------------------------------------------------------


class _Source:
    """Raw messages ``(topic, msgtype, log_time_ns, cdr_bytes)`` of a bag, damage -> BagError."""

    def __init__(self, path, quiet: bool = False):
        self.path = Path(path)
        if not self.path.exists():
            raise BagError("does not exist", path=self.path)
        self.salvage = False
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int | None] = {}
        self._reader = None
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.path)
            reader.open()
            for c in reader.connections:    # a damaged metadata.yaml: counts or names of the wrong type
                self.topics[str(c.topic)] = str(c.msgtype)
                self.counts[c.topic] = (self.counts.get(c.topic) or 0) + int(c.msgcount)
        except Exception as exc:  # ReaderError, OSError, struct/yaml errors from a damaged bag
            self._open_error = exc
            self.topics, self.counts = {}, {}
            self._files = self._mcap_files()
            self.salvage = True
            if not quiet:
                log.warning("%s: cannot open the bag index (%s); reading it linearly", self.path, exc)
            self._scan_topics()
        else:
            self._reader = reader

    def _mcap_files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        files = []
        meta = self.path / "metadata.yaml"
        if meta.is_file():
            try:
                import yaml

                info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
                files = [self.path / f for f in info.get("relative_file_paths", [])]
                files = [f for f in files if f.suffix == ".mcap" and f.is_file()]
            except Exception:
                files = []
        if not files:
            files = sorted(self.path.glob("*.mcap"))
        if not files:
            raise BagError(f"not a readable bag ({self._open_error}) and no .mcap file inside", path=self.path)
        return files

    def _scan_topics(self) -> None:
        """Salvage mode: learn the topics from the Channel records (stops at the first damage,
        or once one profile's depth, colour and camera_info topics are all known)."""
        def enough() -> bool:
            return any(p.depth in self.topics and p.color_info in self.topics and p.depth_info in self.topics
                       and (p.color_compressed in self.topics or p.color_raw in self.topics)
                       for p in P.PROFILES.values())

        for f in self._files:
            try:
                for kind, rec, _ in _stream_records(f, want_messages=False):
                    if kind == "channel":
                        self.topics[rec[0]] = rec[1]
                        self.counts[rec[0]] = None
                        if enough():
                            break
            except BagError:
                pass  # reported when the messages are read

    def names(self) -> str:
        """The file(s) to name in an error."""
        if self.path.is_file():
            return str(self.path)
        files = self._files if self.salvage else sorted(self.path.glob("*.mcap"))
        return ", ".join(str(f) for f in files) or str(self.path)

    def messages(self, topics) -> Iterator[tuple[str, str, int, Any]]:
        topics = set(topics)
        if self._reader is not None:
            conns = [c for c in self._reader.connections if c.topic in topics]
            if not conns:
                return
            n = 0
            try:
                for conn, ts, raw in self._reader.messages(connections=conns):
                    n += 1
                    yield conn.topic, conn.msgtype, ts, raw
            except BagError:
                raise
            except Exception as exc:
                raise BagError(f"corrupt bag: reading failed after {n} messages: {exc}",
                               path=self.names()) from exc
            return
        for f in self._files:
            for kind, rec, _ in _stream_records(f, want_messages=True):
                if kind == "message" and rec[0] in topics:
                    yield rec

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:
                pass
            self._reader = None


def _stream_records(path: Path, want_messages: bool):
    """Linear scan of one MCAP file: ('channel', (topic, msgtype), None) and
    ('message', (topic, msgtype, log_time, data), None) in file order; damage -> BagError."""
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    n = 0
    footer = False
    with open(path, "rb") as fh:
        try:
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 31)
            for rec in reader.records:
                if isinstance(rec, Message):
                    if want_messages:
                        ch = channels.get(rec.channel_id)
                        if ch is not None:
                            n += 1
                            yield "message", (ch[0], ch[1], int(rec.log_time), rec.data), None
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                    yield "channel", channels[rec.id], None
                elif isinstance(rec, Footer):
                    footer = True
        except GeneratorExit:
            raise
        except Exception as exc:
            from mcap.exceptions import EndOfFile

            size = path.stat().st_size
            if isinstance(exc, EndOfFile):
                what = f"truncated MCAP: the file ends inside a record (file size {size} bytes)"
            else:
                what = (f"corrupt MCAP record near byte {fh.tell()} of {size} "
                        f"({type(exc).__name__}: {exc})")
            raise BagError(f"{what}; {n} messages were read before the damage", path=path) from exc
    if not footer:
        raise BagError(f"truncated MCAP: no footer; {n} messages were read before the end", path=path)


def detect_profile(path) -> str:
    """``"note10"`` or ``"azure_kinect"`` from a bag's topics (BagError if neither)."""
    src = _Source(path)
    try:
        return P.profile_from_topics(src.topics, path=path).name
    finally:
        src.close()


# ------------------------------------------------------------------------------------------
# frame reader
# ------------------------------------------------------------------------------------------

_AUX_TOL_NS = 1_000_000  # confidence/IR belong to the depth image of the same stamp (1 ms slack)
_MAX_WAITING_FOR_CALIBRATION = 8  # decided pairs held while camera_info / tf is missing


class FrameReader:
    """Iterable of :class:`~grape_yield_ros.core.types.Frame` from one bag, in bag order.

    ``path``: a rosbag2 directory or a bare ``.mcap``. ``params``: :class:`IngestParams`
    (``pair_tolerance_ms``). ``calibration``: a Calibration or the path of a calibration
    YAML; it wins over the bag's CameraInfo + /tf_static.

    Attributes: ``profile`` ("note10" / "azure_kinect"), ``calibration`` (resolved on
    first access or while iterating), ``stats`` (counts: messages per kind, ``frames``,
    ``unpaired_color``, ``unpaired_depth``, ``missing_confidence``, ``missing_ir``,
    ``dropped_bad``), ``expected_frames`` (from the bag index; None for a damaged bag),
    ``error`` (the BagError raised at damage, else None).

    Frame fields set: ``index`` (0-based pair index), ``stamp_ns`` (depth stamp),
    ``depth_m`` (float32 m, NaN invalid), ``confidence`` (note10: mono8/255; azure:
    None), ``ir`` (azure: uint16), ``color_compressed`` + ``color_format`` or ``color``
    (BGR), ``color_stamp_ns``, frame ids, ``profile``, ``source`` (bag path) and
    ``extras`` (``depth_encoding``, ``color_encoding``, nearest ``fix`` / ``imu`` within
    1 s as dicts, when the bag has them; ``depth_to_rgb``, the Azure driver's own registered
    depth of the capture, float32 metres at the colour size, when the bag carries that topic).
    """

    def __init__(self, path, *, params: IngestParams = IngestParams(), calibration=None):
        from ..core.types import Calibration

        self.path = Path(path)
        self.params = params
        self._src = _Source(self.path)
        self._src.close()  # reopened per iteration
        try:
            self._prof = P.profile_from_topics(self._src.topics, path=self.path)
        except BagError:
            if not self._src.salvage:
                raise
            raise BagError(f"truncated or corrupt before its depth topic was declared (index: "
                           f"{self._src._open_error}; topics before the damage: {sorted(self._src.topics)}); "
                           f"no frame can be read", path=self._src.names()) from None
        self.profile = self._prof.name
        if calibration is not None and not isinstance(calibration, Calibration):
            calibration = Calibration.from_yaml(calibration)
        self._given_calibration = calibration
        self._calibration = calibration
        self.error: BagError | None = None
        self.stats: dict[str, int] = collections.Counter()
        counts = self._src.counts
        color_topics = [t for t in (self._prof.color_compressed, self._prof.color_raw) if t in self._src.topics]
        if len(color_topics) > 1:
            log.warning("%s has both %s; using %s", self.path, color_topics, color_topics[0])
        self._color_topic = color_topics[0] if color_topics else ""
        if not self._color_topic and not self._src.salvage:
            wanted = " or ".join(t for t in (self._prof.color_compressed, self._prof.color_raw) if t)
            raise BagError(f"no colour topic ({wanted}): no frame can be paired; the bag holds "
                           f"{sorted(self._src.topics)}", path=self.path)
        dn, cn = counts.get(self._prof.depth), counts.get(self._color_topic) if self._color_topic else 0
        self.expected_frames = None if (dn is None or cn is None) else min(dn, cn)

    # -- calibration -----------------------------------------------------------------------
    @property
    def calibration(self):
        """The Calibration frames carry (given one, else from the bag; CalibrationError if none)."""
        if self._calibration is None:
            self._calibration = self._prescan_calibration()
        return self._calibration

    def _prescan_calibration(self):
        st = CalibrationCollector(self._prof, str(self.path))
        src = _Source(self.path, quiet=True)
        ts = _typestore()
        try:
            for topic, msgtype, _, raw in src.messages([self._prof.color_info, self._prof.depth_info,
                                                         P.TF_STATIC_TOPIC]):
                try:
                    msg = ts.deserialize_cdr(raw, msgtype)
                except Exception as exc:   # a damaged schema name (KeyError) or message (SerdeError)
                    raise BagError(f"message on {topic} cannot be decoded ({type(exc).__name__}: {exc})",
                                   path=src.names()) from None
                st.feed(topic, msg)
                if st.complete():
                    break
        except BagError as exc:
            if not st.complete():
                raise CalibrationError(f"{self.path}: calibration incomplete before the bag damage: {exc}") from exc
        finally:
            src.close()
        return st.build()

    # -- iteration -----------------------------------------------------------------------
    def __len__(self) -> int:
        if self.expected_frames is None:
            raise TypeError("frame count unknown (damaged bag)")
        return self.expected_frames

    def __iter__(self) -> Iterator:
        return self._frames()

    def _frames(self):
        registered = bool(self._prof.depth_to_rgb) and self._prof.depth_to_rgb in self._src.topics
        asm = FrameAssembler(self._prof, self.params, calibration=self._given_calibration or self._calibration,
                             where=str(self.path), color_topic=self._color_topic or None, source=str(self.path),
                             driver_registered=registered)
        asm.expect_aux = {k: bool(t) and (t in self._src.topics or self._src.salvage)
                          for k, t in asm.aux_topics.items()}
        asm.expect_side = {k: bool(t) and t in self._src.topics for k, t in (("fix", self._prof.fix),
                                                                             ("imu", self._prof.imu))}
        self.stats = asm.stats
        self.error = None
        ts = _typestore()
        if not self._color_topic:
            log.warning("%s: no colour topic (%s); no frame can be paired", self.path,
                        " or ".join(t for t in (self._prof.color_compressed, self._prof.color_raw) if t))
        topics = [t for t in asm.topics if t in self._src.topics or self._src.salvage]  # salvage: topics partly known
        damage: BagError | None = None
        src = _Source(self.path, quiet=True)
        try:
            msgs = src.messages(topics)
            while True:
                try:
                    topic, msgtype, log_ns, raw = next(msgs)
                except StopIteration:
                    break
                except BagError as exc:
                    damage = exc
                    break
                try:
                    msg = ts.deserialize_cdr(raw, msgtype)
                except Exception as exc:
                    damage = BagError(f"message on {topic} at log time {log_ns} cannot be decoded "
                                      f"({type(exc).__name__}: {exc}); the bag is corrupt from here",
                                      path=src.names())
                    break
                yield from asm.push(topic, msg, log_ns)
            # end of data (or damage): decide and emit everything read so far
            asm.strict_aux = damage is not None
            try:
                yield from asm.finish()
            except CalibrationError as exc:
                if damage is not None:
                    raise CalibrationError(f"{self.path}: frames were read before the damage but the calibration "
                                           f"is incomplete ({exc}); damage: {damage}") from damage
                raise
            if self._calibration is None:
                self._calibration = asm.calibration
        finally:
            src.close()
            if asm.stats["unpaired_color"] or asm.stats["unpaired_depth"]:
                log.info("%s: %d colour and %d depth message(s) had no partner within %.1f ms", self.path,
                         asm.stats["unpaired_color"], asm.stats["unpaired_depth"], self.params.pair_tolerance_ms)
        if damage is not None:
            self.error = damage
            raise damage


def _typestore():
    from ..messages.typestore import get_typestore

    return get_typestore()


def image_sizes(path) -> tuple[str, tuple[int, int], tuple[int, int]]:
    """(profile, colour (width, height), depth (width, height)) from a bag's first colour and depth
    images, for bags that carry no calibration yet (``calibrate``). BagError when either is missing."""
    from ..messages.conversions import compressed_size

    reader = FrameReader(path)
    prof, color_topic = reader._prof, reader._color_topic
    src = _Source(path, quiet=True)
    ts = _typestore()
    sizes: dict[str, tuple[int, int]] = {}
    try:
        for topic, msgtype, _, raw in src.messages([prof.depth, color_topic]):
            if topic in sizes:
                continue
            msg = ts.deserialize_cdr(raw, msgtype)
            if hasattr(msg, "format"):
                size = compressed_size(msg.data)
                if size is None:
                    continue
            else:
                size = (int(msg.width), int(msg.height))
            sizes[topic] = size
            if len(sizes) == 2:
                break
    finally:
        src.close()
    if prof.depth not in sizes or color_topic not in sizes:
        raise BagError(f"no readable {'depth' if prof.depth not in sizes else 'colour'} image", path=path)
    return prof.name, sizes[color_topic], sizes[prof.depth]
