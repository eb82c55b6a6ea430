"""`osp replay IN_BAG OUT_BAG`: the occupancy node's sync and inference, offline, over a bag.

    osp replay msg_fixtures/drive_small out/drive_small_occ --eval
    osp replay run.mcap out/occ --params my.params.yaml --checkpoint model.pt --copy-all

Reads IN_BAG (a rosbag2 folder or a bare .mcap) in bag order and feeds every image and
CameraInfo of the node's camera inputs through the node's own pieces (osp_ros.assembly):
the SetCollector (header stamps, the node's sync parameters) and the OccupancyPipeline
(PoIs, thresholds, model). Unlike the live node, which infers only the newest set,
replay processes *every* complete set, as fast as the CPU allows, and writes OUT_BAG (a
new rosbag2 MCAP folder) with

    /occupancy_node/occupancy   sensor_msgs/PointCloud2 (the live node's topic), one per
                     complete set, log time and header stamp = the anchor image's stamp, frame
                     base_frame, the node's fields (x y z confidence rgb label, point_step 24)
    --copy TOPIC     input topics copied unchanged (raw CDR, same log times); --copy-all

Which bag topics are a camera's inputs: the node's own rule (osp_ros/topics.py) under remap
rules, `--remap FROM:=TO` (as `--ros-args -r` gives them to the node) after those of
`--inputs PRESET` (nuscenes, autoware, none); `--inputs auto` (the default) takes the first
preset whose anchor camera image topic is in the bag. The preset's own parameters apply over
the params file's, as the launch file's `inputs:=` sets them (autoware: ego_motion.odom_frame
map, said on stderr).

Parameters come from the same params file the node reads (`--params`, default the
installed config/osp.params.yaml; the `/**:` section, then the `occupancy_node:` one).
model.checkpoint and calibration_file there are used unless `--checkpoint` /
`--calibration` say otherwise. Extrinsics follow the node's `extrinsics_source`: tf takes
the bag's /tf_static (each camera's frame = the frame_id of its first CameraInfo, else of its
first image); yaml takes `--calibration`, else calibration_file, else the file
`<IN_BAG>.calibration.yaml` beside the bag, else the installed
config/calibration_nuscenes.yaml; auto (the default) takes /tf_static when it reaches every
camera's frame, else the yaml choice except the installed file (as the node, auto never
adopts the nuScenes rig's calibration on its own). `--calibration` always means yaml.

Ego motion follows the node's `ego_motion.*` (osp_ros/ego_motion.py): the bag's /tf (with
/tf_static for frames in between) and its odometry (the node's ~/input/odometry under the
remap rules: /odom for the nuscenes preset) are read before the sets, all of them, so each
set is compensated with the samples around its stamps as the live node, which waits for
them, is. The summary counts the sets per motion source and says why any ran without.

pois.mode path follows the bag's nav_msgs/Path on the node's ~/input/path (under the remap
rules; `--remap ~/input/path:=/plan`): each path taken at its log time, each set's corridor
moved to base_frame through the bag's /tf at the anchor stamp, as the node does (the
previous corridor kept when the newest path cannot be used; sets before the first usable
path dropped). `--eval` refuses the mode: a corridor is not the Occ3D grid.

What differs from the live node, on purpose: no wall clock, so no staleness and no
degraded mode (a set missing a camera is dropped as "missing CAM_X", counted in the
summary; sync.min_cameras still bounds what the pipeline accepts), and no superseding.

`--eval` scores each cloud against the ground truth of the same stamp when the bag has it
(/ground_truth/occupancy + /ground_truth/mask_camera, scheme in osp_ros.bag_io), Occ3D
style on the 200x200x16 grid at 0.4 m: the voxels scored are those inside the camera mask
that hold a PoI of the frame; a PoI voxel without a published point counts as predicted
free. With the PoIs at the Occ3D grid itself (pois.mode grid, pois.range the Occ3D box,
pois.voxel_size 0.4) this is the standard camera-mask mIoU; with coarser PoIs it is that
metric sampled at the PoIs.

Exit status: 0 done; 130 interrupted (Ctrl-C, SIGTERM: the output bag is closed and holds
every cloud written before); 2 bad input (missing bag, no image topics, bad parameters,
unreadable checkpoint or calibration), with the reason on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import statistics
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_TOPIC",
    "ReplayError",
    "ReplayOptions",
    "ReplayStats",
    "Replayer",
    "add_arguments",
    "replay",
    "run",
]

DEFAULT_TOPIC = "/occupancy_node/occupancy"  # the live node's ~/occupancy under its default name
EXIT_OK, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 2, 130


class ReplayError(RuntimeError):
    """Bad input for a replay; the message says what to fix."""


@dataclass(frozen=True)
class ReplayOptions:
    """What one replay does: the options of `osp replay` (module docstring), as values.

    `params_overrides` ({name: value}, nested as under a params file's `ros__parameters` or
    with dotted names) is set over the params file, by the params file's rules.
    """

    in_bag: str | os.PathLike
    out_bag: str | os.PathLike
    params: str | os.PathLike | None = None  # None: the installed config/osp.params.yaml
    params_overrides: Mapping[str, Any] | None = None
    checkpoint: str | os.PathLike | None = None  # None: model.checkpoint of the params
    runtime: str | None = None  # None: model.runtime of the params
    onnx: str | os.PathLike | None = None  # None: model.onnx of the params
    calibration: str | os.PathLike | None = None  # None: extrinsics_source of the params
    inputs: str = "auto"  # remap preset: auto, nuscenes, autoware, none
    remap: tuple[str, ...] = ()  # FROM:=TO rules, after the preset's
    copy: tuple[str, ...] = ()  # input topics copied to the output
    copy_all: bool = False
    eval: bool = False
    max_sets: int | None = None
    topic: str = DEFAULT_TOPIC
    compress: bool = False
    progress: bool = True
    verbose: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ReplayOptions:
        """The options of parsed `osp replay` arguments (add_arguments)."""
        return cls(
            in_bag=args.in_bag,
            out_bag=args.out_bag,
            params=args.params,
            checkpoint=args.checkpoint,
            runtime=args.runtime,
            onnx=args.onnx,
            calibration=args.calibration,
            inputs=args.inputs,
            remap=tuple(args.remap or ()),
            copy=tuple(args.copy or ()),
            copy_all=args.copy_all,
            eval=args.eval,
            max_sets=args.max_sets,
            topic=args.topic,
            compress=args.compress,
            progress=args.progress,
            verbose=args.verbose,
        )


class _Interrupted(BaseException):
    """SIGINT/SIGTERM during a replay (a BaseException, so `except Exception` lets it pass)."""


@dataclass
class ReplayStats:
    """What a replay did; `summary()` is the closing report."""

    sets_processed: int = 0  # complete sets handed to the pipeline (or dropped just before)
    published: int = 0
    dropped_sets: list = field(default_factory=list)  # (anchor stamp, reason) of replay's own set drops
    bad_images: Counter = field(default_factory=Counter)  # per camera
    bad_infos: Counter = field(default_factory=Counter)  # per camera
    latency_s: list = field(default_factory=list)  # pipeline time per published set
    stage_s: dict = field(default_factory=dict)  # pipeline stage -> seconds per published set
    loop_s: float = 0.0  # wall time from the first message read to the last set done
    first_cloud_s: float = 0.0  # of it, until the first cloud was written (includes warm-up)
    stamps: list = field(default_factory=list)  # anchor stamps of the published clouds
    interrupted: bool = False
    max_sets_reached: bool = False
    eval_frames: int = 0
    metric: Any = None
    sync: Any = None  # the collector's SyncStats, once it exists
    ego_motion: Counter = field(default_factory=Counter)  # published sets per compensation source label
    motion_reasons: Counter = field(default_factory=Counter)  # why sets ran uncompensated
    backbone_runtime: str = ""  # the model's concrete backbone runtime (model.backbone_runtime)
    runtime: str = ""  # what ran the model (assembly.load_model's line)
    observed: list = field(default_factory=list)  # PoIs some camera sees (the decoder's points), per set
    path_problems: Counter = field(default_factory=Counter)  # pois.mode path: sets on the previous corridor, why

    @property
    def dropped(self) -> Counter:
        """Replay's own set drops, by reason."""
        return Counter(reason for _, reason in self.dropped_sets)

    def all_dropped_sets(self) -> list[tuple[int, str]]:
        """(anchor stamp, reason) of every dropped set, the collector's and replay's own, by stamp."""
        sync = list(self.sync.dropped_sets) if self.sync is not None else []
        return sorted(sync + self.dropped_sets)

    @property
    def steady_rate(self) -> float | None:
        """Sets per second after the first cloud (which carries the model's warm-up)."""
        span = self.loop_s - self.first_cloud_s
        return (self.published - 1) / span if self.published > 1 and span > 0 else None

    def summary(self) -> str:
        from ..sync import REASON_DUPLICATE, REASON_LATE, SyncStats

        sync = self.sync if self.sync is not None else SyncStats()

        frame_reasons = (REASON_LATE, REASON_DUPLICATE)
        set_drops = Counter({r: n for r, n in sync.dropped.items() if r not in frame_reasons})
        set_drops.update(self.dropped)
        seen = sync.emitted + sum(n for r, n in sync.dropped.items() if r not in frame_reasons)
        lines = [f"sets: {seen} seen, {self.published} published, {sum(set_drops.values())} dropped"]
        if set_drops:
            lines.append("dropped: " + "; ".join(f"{r}: {n}" for r, n in sorted(set_drops.items())))
            lines += [f"  dropped set {stamp / 1e9:.6f} s: {reason}" for stamp, reason in self.all_dropped_sets()]
        frame_drops = {r: sync.dropped[r] for r in frame_reasons if sync.dropped.get(r)}
        if frame_drops:
            lines.append("frames dropped: " + "; ".join(f"{r}: {n}" for r, n in frame_drops.items()))
        if sync.resets:
            lines.append(f"sync resets (stamps jumped back): {sync.resets}")
        if self.bad_images:
            lines.append(
                "bad images (camera left out of that frame): "
                + "; ".join(f"{c}: {n}" for c, n in sorted(self.bad_images.items()))
            )
        if self.bad_infos:
            lines.append(
                "bad CameraInfo (ignored): " + "; ".join(f"{c}: {n}" for c, n in sorted(self.bad_infos.items()))
            )
        if self.latency_s:
            ms = [1000 * v for v in self.latency_s]
            lines.append(
                f"latency per set: median {statistics.median(ms):.0f} ms, mean {statistics.fmean(ms):.0f} ms, "
                f"max {max(ms):.0f} ms over {len(ms)} sets"
            )
            if self.loop_s > 0:
                rate = self.published / self.loop_s
                line = f"rate: {rate:.2f} sets/s ({self.published} sets in {self.loop_s:.1f} s of replay"
                if self.steady_rate is not None:
                    line += f"; {self.steady_rate:.2f} sets/s after the first"
                lines.append(line + ")")
        if self.ego_motion:
            lines.append(_motion_summary(self.ego_motion, self.motion_reasons))
        if self.path_problems:
            lines.append(
                "pois.mode path, sets on the previous corridor: "
                + "; ".join(f"{why}: {n}" for why, n in sorted(self.path_problems.items()))
            )
        if self.metric is not None:
            if self.eval_frames:
                s = self.metric.summary()
                lines.append(
                    f"eval: mIoU {s['mIoU']:.2f} %, geometric IoU {s['geometric_IoU']:.2f} % over {self.eval_frames} "
                    f"frame(s), {s['voxels']} voxels (camera mask at the PoIs)"
                )
            else:
                lines.append("eval: no cloud had ground truth of its stamp; nothing scored")
        if self.max_sets_reached:
            lines.append("stopped at --max-sets")
        if self.interrupted:
            lines.append(
                f"interrupted: the output bag is closed and holds the {self.published} cloud(s) written before"
            )
        return "\n".join(lines)


def _motion_summary(counts: Counter, reasons: Counter) -> str:
    parts = [
        f"{n} set(s) from {label}" if label != "none" else f"{n} set(s) without compensation"
        for label, n in sorted(counts.items(), key=lambda kv: kv[0] == "none")
    ]
    line = "ego motion: " + ", ".join(parts)
    if reasons:
        line += " (" + "; ".join(f"{r}: {n}" for r, n in sorted(reasons.items())) + ")"
    return line


class _Stopper:
    """SIGINT/SIGTERM -> _Interrupted, deferred while a bag write is in progress."""

    def __init__(self) -> None:
        self.requested = False
        self._critical = 0
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        self.requested = True
        if not self._critical:
            raise _Interrupted()

    @contextlib.contextmanager
    def installed(self) -> Iterator[_Stopper]:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        try:
            yield self
        finally:
            for sig, old in self._old.items():
                signal.signal(sig, old)

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1
        if self.requested and not self._critical:
            raise _Interrupted()


# ------------------------------------------------------------------------------------------
# set-up


def _image_type(values: dict) -> str:
    return "sensor_msgs/msg/CompressedImage" if values["image_transport"] == "compressed" else "sensor_msgs/msg/Image"


def input_remapper(reader: Any, values: dict, inputs: str, remaps: list[str]) -> Any:
    """The Remapper of `--inputs` and `--remap` (module docstring); ReplayError for bad rules."""
    from ..topics import Remapper, camera_topics, parse_remap, preset_remaps

    try:
        explicit = [parse_remap(r) for r in remaps]
    except ValueError as exc:
        raise ReplayError(f"--remap: {exc}") from None
    cams = [str(c) for c in values["cameras"]]
    if inputs != "auto":
        try:
            remapper = Remapper(explicit + preset_remaps(inputs, cams, values.get("autoware.cameras")))
        except ValueError as exc:
            raise ReplayError(f"--inputs {inputs}: {exc}") from None
        remapper.preset = inputs  # which preset's parameters apply (`preset_parameters`)
        return remapper
    present = {t for t, info in reader.topics.items() if info.msgcount > 0}
    anchor = str(values["anchor_camera"])
    for preset in ("nuscenes", "autoware", "none"):
        try:
            remapper = Remapper(explicit + preset_remaps(preset, cams, values.get("autoware.cameras")))
        except ValueError:  # autoware.cameras does not fit these cameras: not an autoware bag then
            continue
        ct = camera_topics(anchor, values["image_transport"], remapper.resolve, remapper.expand)
        if ct.image in present:
            remapper.preset = preset
            return remapper
    remapper = Remapper(explicit)  # nothing matches: _camera_topics names what it looked for
    remapper.preset = "none"
    return remapper


def _camera_topics(reader: Any, values: dict, remapper: Any) -> dict[str, Any]:
    """{camera: CameraTopics} of the cameras, with checks against the bag's topics."""
    from ..topics import camera_topics

    topics = {t: info for t, info in reader.topics.items() if info.msgcount > 0}  # declared but empty: absent
    want_type = _image_type(values)
    out = {}
    for cam in values["cameras"]:
        cam = str(cam)
        ct = camera_topics(cam, values["image_transport"], remapper.resolve, remapper.expand)
        out[cam] = ct
        if ct.image in topics and topics[ct.image].msgtype != want_type:
            raise ReplayError(
                f"{ct.image} has type {topics[ct.image].msgtype}, but image_transport {values['image_transport']!r} "
                f"wants {want_type}"
            )
    if not any(ct.image in topics for ct in out.values()):
        raise ReplayError(
            "no image topics of the node's cameras in the bag (looked for "
            + ", ".join(ct.image for ct in out.values())
            + "; the bag has "
            + (", ".join(sorted(topics)) or "no topics")
            + "; see --inputs and --remap)"
        )
    anchor = out[str(values["anchor_camera"])]
    if anchor.image not in topics:
        raise ReplayError(f"the anchor camera's topic {anchor.image} is not in the bag: no set can open")
    return out


# ------------------------------------------------------------------------------------------
# evaluation


class _Evaluator:
    """Pairs clouds with the ground truth of their stamp and scores them (module docstring)."""

    def __init__(self) -> None:
        from osp_model.metrics import OccupancyMetric

        self.metric = OccupancyMetric()
        self.frames = 0
        self._gt: dict[int, dict] = {}
        self._pred: dict[int, tuple] = {}
        self._poi_mask: tuple[np.ndarray, np.ndarray] | None = None

    def add_gt(self, kind: str, stamp: int, cloud: Any) -> None:
        from ..conversions import cloud_to_points

        self._gt.setdefault(stamp, {})[kind] = cloud_to_points(cloud)
        self._try(stamp)

    def add_prediction(self, stamp: int, xyz: np.ndarray, label: np.ndarray, pois: np.ndarray | None) -> None:
        from ..bag_io import voxel_mask

        if pois is None:
            return
        if self._poi_mask is None or self._poi_mask[0] is not pois:
            self._poi_mask = (pois, voxel_mask(pois))
        self._pred[stamp] = (xyz, label, self._poi_mask[1])
        self._try(stamp)

    def _try(self, stamp: int) -> None:
        from ..bag_io import gt_grid, voxel_labels

        gt = self._gt.get(stamp)
        if stamp not in self._pred or gt is None or "occ" not in gt or "mask" not in gt:
            return
        xyz, label, poi_mask = self._pred.pop(stamp)
        del self._gt[stamp]
        sem, mask = gt_grid(gt["occ"]["xyz"], gt["occ"]["label"], gt["mask"]["xyz"])
        region = mask & poi_mask
        pred = voxel_labels(xyz, label)
        self.metric.update(pred[region], sem[region])
        self.frames += 1


# ------------------------------------------------------------------------------------------
# the replay


def _bag_motion(
    reader: Any, values: dict, remapper: Any, log: Callable[[str], None], with_tf: bool = False
) -> tuple[Any, Any]:
    """(the node's EgoMotion (ego_motion.source), the TransformBuffer it looks /tf up in) fed
    with the bag's whole /tf, odometry (the node's ~/input/odometry under the remap rules) and
    /tf_static (frames in between), read before the replay: offline, the samples after a set's
    last image are there already, as they are for the live node by the time it runs the set
    (it waits for them). `with_tf`: /tf and /tf_static also when the motion takes none
    (pois.mode path moves its paths through the buffer), in the same one read of the bag."""
    from .. import assembly
    from ..topics import ODOMETRY_NAME
    from ..transforms import TransformBuffer

    buffer = TransformBuffer(cache_s=None)
    motion = assembly.build_motion(
        values, buffer, remapper.resolve(ODOMETRY_NAME), lambda target, source: buffer.lookup(target, source), True
    )
    moving = values["ego_motion.source"] != "none"
    if not moving and not with_tf:
        return motion, buffer
    feed = {"/tf_static": lambda m: buffer.add(m), "/tf": motion.add_tf}  # add_tf: into `buffer`, dynamic
    if moving and motion.odometry is not None:
        feed[motion.odometry.topic] = motion.add_odometry
    conns = [
        c
        for c in reader.connections
        if c.topic in feed and c.msgcount > 0 and (c.topic != motion.odometry.topic or c.msgtype.endswith("/Odometry"))
    ]
    bad: Counter = Counter()
    if conns:
        for conn, _, raw in reader.messages(connections=conns):
            try:
                feed[conn.topic](reader.deserialize(raw, conn.msgtype))
            except ValueError:  # TransformError: the node logs and ignores such a message too
                bad[conn.topic] += 1
    if bad:
        log("ignored unusable motion messages: " + "; ".join(f"{t}: {n}" for t, n in sorted(bad.items())))
    return motion, buffer


class Replayer:
    """One replay, in steps: `open` (the params, the bag, the node's pieces built from them as
    the node builds them, the output bag), `run` (the bag in order: `feed` each message,
    `process` each complete set), `close` (the bags). A context manager: `with
    Replayer(options) as r: r.run()`. Bad input raises ReplayError; `stats` is what it did.
    Signals are `replay`'s business: with `stopper`, bag writes are not cut in two."""

    def __init__(
        self,
        options: ReplayOptions,
        log: Callable[[str], None] | None = None,
        stats: ReplayStats | None = None,
        stopper: _Stopper | None = None,
    ):
        self.options = options
        self.log = log or _log
        self.stats = stats if stats is not None else ReplayStats()
        self.stopper = stopper or _Stopper()
        self.reader = None
        self.writer = None
        self.evaluator = None
        self.loop_start = 0.0
        self.going = True
        self.path_topic: str | None = None  # pois.mode path: the bag's ~/input/path

    def __enter__(self) -> Replayer:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Params, input bag, node pieces, output bag; ReplayError for bad input (all closed again)."""
        from ..bag_io import BagError, open_reader

        self.params()
        try:
            self.reader = open_reader(Path(self.options.in_bag))
        except BagError as exc:
            raise ReplayError(str(exc)) from None
        try:
            self.inputs(self.reader)
            self.build(self.reader)
            self.open_writer(self.reader)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close the output bag (never cut by a signal) and the input bag; idempotent."""
        writer, reader, self.writer, self.reader = self.writer, self.reader, None, None
        try:
            if writer is not None:
                with self.stopper.critical():
                    writer.close()
        finally:
            if reader is not None:
                reader.close()

    def params(self) -> None:
        from .. import assembly
        from ..params import default_params_file

        in_bag, out_bag = Path(self.options.in_bag), Path(self.options.out_bag)
        if not in_bag.exists():
            raise ReplayError(f"no such bag: {in_bag}")
        if out_bag.exists():
            raise ReplayError(f"{out_bag} exists already; choose a new output path")
        params = Path(self.options.params) if self.options.params else default_params_file()
        try:
            self.values, ignored = assembly.load_params_file(params)
            if self.options.params_overrides:
                ignored += assembly.override_values(self.values, self.options.params_overrides)
            assembly.check_values(self.values)
            self.spec = assembly.poi_spec(self.values)
        except assembly.ConfigError as exc:
            raise ReplayError(f"{params}: {exc}") from None
        if self.spec.mode == "path" and self.options.eval:
            raise ReplayError(
                f"{params}: --eval scores the Occ3D grid at the PoIs; a corridor along a path is not that grid: "
                "replay with pois.mode grid or boxes to score"
            )
        if ignored:
            self.log(f"params file {params}: ignoring parameters the node does not declare: {', '.join(ignored)}")

    def inputs(self, reader: Any) -> None:
        """Which topics are the cameras', which are copied, and the ground truth for --eval."""
        from ..bag_io import GT_MASK_TOPIC, GT_TOPIC

        opts, values = self.options, self.values
        self.remapper = input_remapper(reader, values, opts.inputs, list(opts.remap))
        self.preset_parameters(self.remapper.preset)
        self.cam_topics = _camera_topics(reader, values, self.remapper)
        present = set(reader.topics)
        self.images = {ct.image: cam for cam, ct in self.cam_topics.items() if ct.image in present}
        self.infos = {ct.info: cam for cam, ct in self.cam_topics.items() if ct.info in present}
        missing = [c for c, ct in self.cam_topics.items() if ct.image not in present]
        if missing:
            self.log(f"no image topic for {', '.join(missing)}: every set will be dropped as missing them")
        topics = reader.topics
        self.copy = list(topics) if opts.copy_all else list(dict.fromkeys(opts.copy))
        unknown = [t for t in self.copy if t not in topics]
        if unknown:
            raise ReplayError(f"--copy {', '.join(unknown)}: not in the bag (it has {', '.join(sorted(topics))})")
        if opts.topic in self.copy:
            raise ReplayError(f"the output topic {opts.topic} is also a copied input topic; pick another with --topic")
        self.path_topic = None
        if self.spec.mode == "path":
            self.path_topic = self.path_input_topic(reader)
        self.gt_kind = {}
        if opts.eval:
            if GT_TOPIC not in topics or GT_MASK_TOPIC not in topics:
                raise ReplayError(f"--eval needs {GT_TOPIC} and {GT_MASK_TOPIC} in the bag")
            self.evaluator = _Evaluator()
            self.stats.metric = self.evaluator.metric
            self.gt_kind = {GT_TOPIC: "occ", GT_MASK_TOPIC: "mask"}

    def preset_parameters(self, preset: str) -> None:
        """The parameters the inputs' preset sets besides its remaps, over the params file's, as
        the launch file's `inputs:=` (autoware: ego_motion.odom_frame map)."""
        from ..topics import preset_parameters

        for name, value in preset_parameters(preset).items():
            if self.values[name] != value:
                self.log(f"inputs {preset}: {name} {value} (was {self.values[name]}), as the launch preset sets it")
                self.values[name] = value

    def path_input_topic(self, reader: Any) -> str:
        """pois.mode path: the bag's topic of the node's ~/input/path (under the remap rules)."""
        from ..topics import PATH_INPUT_NAME

        topic = self.remapper.resolve(PATH_INPUT_NAME)
        info = reader.topics.get(topic)
        if info is None or info.msgcount == 0 or not info.msgtype.endswith("/Path"):
            paths = sorted(t for t, i in reader.topics.items() if i.msgtype.endswith("/Path") and i.msgcount)
            raise ReplayError(
                f"pois.mode path follows {PATH_INPUT_NAME} ({topic} under the remap rules), which the bag "
                + ("lacks" if info is None or info.msgcount == 0 else f"has as {info.msgtype}, not nav_msgs/msg/Path")
                + (f"; its paths are on {', '.join(paths)}: --remap {PATH_INPUT_NAME}:={paths[0]}" if paths else "")
            )
        return topic

    def path_pois(self, anchor_ns: int) -> Any:
        """pois.mode path: the set's corridor, as the node's `_path_pois` (the previous corridor
        when the newest path cannot be used, None before the first); each reason logged once."""
        from ..ego_motion import max_gap
        from ..path_query import path_defaults

        values, base, ns = self.values, self.base_frame, self.pipeline.motion.extrapolation_ns

        def to_base(frame: str, at: int) -> Any:
            return np.eye(4) if frame == base else self.tf.lookup(base, frame, at, ns, max_gap(ns))

        corridor, why = self.path.points(
            anchor_ns, to_base, path_defaults(values), float(values["path.max_age"]), int(values["pois.max_points"])
        )
        if why:
            kind = why.split(":")[0]  # "the newest path is stale", without this set's figures
            if kind not in self.path_logged:
                self.path_logged.add(kind)
                kept = "the set dropped" if corridor is None else f"the previous corridor ({len(corridor)} points) kept"
                self.log(f"set {anchor_ns / 1e9:.6f} s, pois.mode path: {why}; {kept}")
            if corridor is not None:  # a dropped set is counted with the drops
                self.stats.path_problems[kind] += 1
        return corridor

    def build(self, reader: Any) -> None:
        """Extrinsics, ego motion, model, pipeline and collector, as the node builds them."""
        import torch

        from .. import assembly
        from ..calibration import CalibrationError
        from ..extrinsics import resolve_extrinsics
        from ..transforms import norm_frame

        values = self.values
        try:
            extrinsics, calib_from = resolve_extrinsics(
                Path(self.options.in_bag), reader, values, self.options.calibration, self.cam_topics
            )
        except CalibrationError as exc:
            raise ReplayError(str(exc)) from None
        try:
            assembly.camera_frames(values, extrinsics)
        except assembly.ConfigError as exc:
            raise ReplayError(f"calibration {calib_from}: {exc}") from None
        motion, frames = _bag_motion(reader, values, self.remapper, self.log, with_tf=self.path_topic is not None)
        torch.set_num_threads(int(values["model.threads"]))
        opts = self.options
        chosen = {"model.checkpoint": opts.checkpoint, "model.runtime": opts.runtime, "model.onnx": opts.onnx}
        model_values = dict(values, **{k: str(v) for k, v in chosen.items() if v})
        try:
            model, self.stats.runtime = assembly.load_model(model_values, values["model.device"])
        except assembly.ConfigError as exc:
            raise ReplayError(str(exc)) from None
        self.pipeline = assembly.build_pipeline(values, model, extrinsics, self.spec, motion)
        self.stats.backbone_runtime = getattr(model, "backbone_runtime", model_values["model.runtime"])
        self.collector = assembly.build_collector(values, drop_log=None)  # the report lists every dropped set
        self.stats.sync = self.collector.stats
        self.base_frame = norm_frame(values["base_frame"])
        if self.path_topic is not None:
            from ..path_pois import PathFollower

            self.path, self.tf, self.path_logged = PathFollower(), frames, set()
        order = " else ".join(src.label for src in motion.sources) or "none"
        self.log(
            f"model runtime {self.stats.runtime}; calibration {calib_from}; "
            f"ego motion {values['ego_motion.source']} "
            f"({order}); PoIs {self.spec.mode} ({self.spec.count} points before selection)"
        )

    def open_writer(self, reader: Any) -> None:
        from ..bag_io import BagError, BagWriter, reliable_qos

        try:
            self.writer = BagWriter(Path(self.options.out_bag), compress=self.options.compress)
        except BagError as exc:
            raise ReplayError(str(exc)) from None
        self.writer.add_topic(self.options.topic, "sensor_msgs/msg/PointCloud2", reliable_qos())
        for topic in self.copy:
            conn = reader.topics[topic].connections[0]
            self.writer.add_topic(
                topic,
                conn.msgtype,
                getattr(conn.ext, "offered_qos_profiles", None) or reliable_qos(),
                msgdef=conn.msgdef.data or None,
                digest=conn.digest or None,
            )

    def process(self, frame_set: Any) -> None:
        from .. import assembly
        from ..pipeline import PipelineError

        stats, pipeline = self.stats, self.pipeline
        stats.sets_processed += 1
        reason = assembly.no_info_reason(pipeline, frame_set) or assembly.no_extrinsics_reason(pipeline, frame_set)
        if reason:
            stats.dropped_sets.append((frame_set.stamp_ns, reason))
            return
        points = None
        if self.path_topic is not None:
            points = self.path_pois(frame_set.stamp_ns)
            if points is None:
                stats.dropped_sets.append((frame_set.stamp_ns, "pois.mode path: no usable path yet"))
                return
        t0 = time.perf_counter()
        try:
            result = pipeline.process(frame_set, points=points)
        except PipelineError as exc:
            stats.dropped_sets.append((frame_set.stamp_ns, f"failed: {exc}"))
            return
        stats.latency_s.append(time.perf_counter() - t0)
        stats.observed.append(result.num_observed)
        for stage, sec in result.timings.items():
            stats.stage_s.setdefault(stage, []).append(sec)
        for cam, err in result.camera_errors.items():
            if err.startswith("bad image"):
                stats.bad_images[cam] += 1
        self.motion_note(result)
        cloud = assembly.result_to_cloud(result, self.base_frame)
        with self.stopper.critical():  # the cloud, its count and its line go together or not at all
            self.writer.write_msg(self.options.topic, result.stamp_ns, cloud)
            stats.published += 1
            stats.stamps.append(result.stamp_ns)
            if stats.published == 1:
                stats.first_cloud_s = time.perf_counter() - self.loop_start
            if self.options.verbose:
                print(f"cloud {result.stamp_ns} {len(result.xyz)} points", flush=True)
        if self.evaluator is not None:
            self.evaluator.add_prediction(result.stamp_ns, result.xyz, result.label, pipeline.pois)
            stats.eval_frames = self.evaluator.frames

    def motion_note(self, result: Any) -> None:
        """Count the set's compensation; log a change of source and the first of each reason."""
        self.stats.ego_motion[result.ego_motion] += 1
        note = self.pipeline.motion.transition(result.ego_motion, result.ego_motion_reason)
        if note:
            self.log(note[1])
        reason = result.ego_motion_reason
        if reason:
            if not self.stats.motion_reasons:
                self.log(f"set {result.stamp_ns / 1e9:.6f} s without ego-motion compensation: {reason}")
            self.stats.motion_reasons[reason] += 1

    def run_sets(self, sets: list) -> bool:
        """Process sets; False once --max-sets is reached (the rest is not read)."""
        for s in sets:
            self.process(s)
            if self.options.max_sets is not None and self.stats.sets_processed >= self.options.max_sets:
                self.stats.max_sets_reached = True
                return False
        return True

    def run(self) -> None:
        """Every wanted message of the bag in order (`feed`), then the sets still open."""
        from tqdm import tqdm

        reader = self.reader
        wanted = set(self.images) | set(self.infos) | set(self.copy) | set(self.gt_kind) | {self.path_topic}
        conns = [c for c in reader.connections if c.topic in wanted]
        bar = tqdm(
            total=sum(c.msgcount for c in conns),
            unit="msg",
            desc="replay",
            disable=None if self.options.progress else True,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        self.loop_start = time.perf_counter()
        try:
            for conn, logtime, raw in reader.messages(connections=conns):
                bar.update(1)
                if self.feed(conn, logtime, raw):
                    bar.set_postfix(published=self.stats.published, refresh=False)
                if not self.going:
                    break
            if self.going:
                self.run_sets(self.collector.flush())
        finally:
            self.stats.loop_s = time.perf_counter() - self.loop_start
            bar.close()

    def feed(self, conn: Any, logtime: int, raw: bytes) -> bool:
        """One message of the bag (its connection, log time, CDR): copied, and used when it is a
        CameraInfo, an image (into the sync; complete sets are processed) or ground truth.
        True when it was an image the sync took; `going` turns False at --max-sets."""
        from .. import assembly
        from ..conversions import stamp_to_ns

        reader, topic = self.reader, conn.topic
        if topic in self.copy:
            with self.stopper.critical():
                self.writer.write(topic, logtime, raw)
        if topic in self.infos:
            cam = self.infos[topic]
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                assembly.intrinsics_from_info(self.pipeline, cam, msg, bool(self.values["images_rectified"]))
            except ValueError:
                self.stats.bad_infos[cam] += 1
        elif topic in self.images:
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                stamp = stamp_to_ns(msg.header.stamp)
            except ValueError:
                self.stats.bad_images[self.images[topic]] += 1
                return False
            self.going = self.run_sets(self.collector.add(self.images[topic], stamp, msg))
            return True
        elif topic == self.path_topic:  # received at its log time, as the node on the bag's clock
            self.path.add(reader.deserialize(raw, conn.msgtype), logtime, int(self.values["path.max_poses"]))
        elif topic in self.gt_kind:
            msg = reader.deserialize(raw, conn.msgtype)
            self.evaluator.add_gt(self.gt_kind[topic], stamp_to_ns(msg.header.stamp), msg)
            self.stats.eval_frames = self.evaluator.frames
        return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp replay`."""
    parser.add_argument("in_bag", help="input bag: a rosbag2 folder or a bare .mcap")
    parser.add_argument("out_bag", help="output rosbag2 folder (must not exist)")
    parser.add_argument("--params", help="the node's params file (default: the installed config/osp.params.yaml)")
    parser.add_argument(
        "--checkpoint", help="model checkpoint (default: model.checkpoint of the params, else the shipped model)"
    )
    parser.add_argument(
        "--runtime",
        choices=("torch", "onnxruntime", "openvino"),
        help="what runs the model (default: model.runtime of the params, else torch)",
    )
    parser.add_argument("--onnx", help="`osp export-onnx` directory for --runtime onnxruntime / openvino")
    parser.add_argument(
        "--calibration",
        help="calibration YAML (default: extrinsics_source of the params: /tf_static of the bag or a YAML file)",
    )
    parser.add_argument(
        "--inputs",
        default="auto",
        choices=("auto", "nuscenes", "autoware", "none"),
        help="remap preset naming the bag's camera topics (default auto: the one the bag matches)",
    )
    parser.add_argument(
        "--remap",
        action="append",
        metavar="FROM:=TO",
        help="a remap rule of the node's inputs, e.g. ~/input/CAM_FRONT/image:=/front/image (repeatable)",
    )
    parser.add_argument(
        "--copy", action="append", metavar="TOPIC", help="also copy this input topic to the output (repeatable)"
    )
    parser.add_argument("--copy-all", action="store_true", help="copy every input topic")
    parser.add_argument(
        "--eval", action="store_true", help="score clouds against /ground_truth/* of the same stamp (mIoU)"
    )
    parser.add_argument("--max-sets", type=int, help="stop after this many complete sets")
    parser.add_argument("--topic", default=DEFAULT_TOPIC, help=f"output cloud topic (default {DEFAULT_TOPIC})")
    parser.add_argument("--compress", action="store_true", help="zstd-compress the output's MCAP chunks")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.add_argument("-v", "--verbose", action="store_true", help="print a line per cloud written")


def run(args: argparse.Namespace) -> int:
    """`osp replay`: returns the exit status (module docstring)."""
    return replay(ReplayOptions.from_args(args))[0]


def _log(msg: str) -> None:
    print(f"osp replay: {msg}", file=sys.stderr, flush=True)


def replay(options: ReplayOptions) -> tuple[int, ReplayStats]:
    """Run a replay with signal handling and the closing report on stdout; returns the exit
    status (module docstring) and what it did (for `osp bench` and `osp demo`)."""
    log = _log
    stats = ReplayStats()
    if options.max_sets is not None and options.max_sets < 1:
        log("error: --max-sets must be >= 1")
        return EXIT_BAD_INPUT, stats
    stopper = _Stopper()
    rc = EXIT_OK
    with stopper.installed():
        try:
            try:
                with Replayer(options, log, stats, stopper) as replayer:
                    replayer.run()
            except _Interrupted:
                stats.interrupted = True
                rc = EXIT_INTERRUPTED
            except ReplayError as exc:
                log(f"error: {exc}")
                return EXIT_BAD_INPUT, stats
            print(f"replay {options.in_bag} -> {options.out_bag} ({options.topic})")
            print(stats.summary(), flush=True)
        except _Interrupted:  # a second signal while closing or reporting
            stats.interrupted = True
            rc = EXIT_INTERRUPTED
    return rc, stats
