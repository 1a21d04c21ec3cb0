"""What a ``cvd process`` run reports, typed: :meth:`RunSummary.from_report` reads ``report.json``'s dict.

Only the parts that the end-of-run summary (:func:`cvd.cli.summary_text`) shows are typed here;
``report.json`` itself is written by :func:`cvd.pipeline.process` and documented in docs/output_format.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .sfm import FocalCheck


@dataclass
class SfmSummary:
    registered: int  # frames with a pose from the map
    points: int  # sparse points kept
    focal: FocalCheck | None = None
    path_breaks: list[str] = field(default_factory=list)  # frames at which the camera path jumps
    cut_off: list[str] = field(default_factory=list)  # frames dropped off the path's longest piece
    poses: str = "colmap"  # where the poses came from: "colmap" or "flow" (cvd/flow_poses.py)
    colmap_failure: str | None = None  # why COLMAP's map was not used (sfm.poses "auto")
    rotation_only: bool = False  # poses from the flow of a camera that only turns


@dataclass
class Losses:
    total: float
    spatial: float  # px
    disparity: float


@dataclass
class WarmStartSummary:
    triangulated_fraction: float  # share of the pixels triangulated from the flow
    restarts: int = 0  # times the loss climbed and the best state was restored
    lr_scale: float | None = None  # learning-rate factor it finished at (with restarts)


@dataclass
class FinetuneSummary:
    pairs: int
    epoch_pairs: int  # of the pairs, those sampled in the epochs
    pairs_dropped: int  # for too little valid flow
    initial: Losses  # the prior's losses
    final: Losses
    warm_start: WarmStartSummary | None = None
    training_dtype: str | None = None


@dataclass
class InbetweenSummary:
    """The frames between keyframes (long clips)."""

    frames: int
    registered: int  # placed by PnP on the flow from a keyframe
    interpolated: int  # kept the pose interpolated between their keyframes


@dataclass
class MachineSummary:
    """What ran the work: a GPU's name, or the CPU's model, instruction set and threads."""

    device: str
    gpu: str | None = None
    cpu: str | None = None
    instruction_set: str | None = None
    threads: int | None = None


@dataclass
class RunSummary:
    """One ``cvd process`` run; the stage parts are None for stages the run did not reach."""

    status: str  # "complete" or "partial"
    stopped_after: str | None
    total_seconds: float
    seconds: dict[str, float]  # per stage
    peak_rss_mb: float  # over the stages
    frames: int
    depth_size: tuple[int, int]  # (W, H)
    outputs: list[str]  # the result folder's files and folders
    sfm: SfmSummary | None = None
    pose_confidence: dict[str, float | None] | None = None  # per frame, from the flow stage (None: not reached)
    finetune: FinetuneSummary | None = None
    inbetween: InbetweenSummary | None = None
    machine: MachineSummary | None = None
    cpu_steal_share: float = 0.0  # the hypervisor's share of the CPU time during the run

    @classmethod
    def from_report(cls, report: dict) -> "RunSummary":
        """The summary of a ``report.json`` dict (as :func:`cvd.pipeline.process` writes it)."""
        stages = report["stages"]
        flow = stages.get("flow")
        machine = report.get("machine")
        return cls(
            status=report["status"], stopped_after=report["stopped_after"], total_seconds=report["total_seconds"],
            seconds=report["seconds"], peak_rss_mb=max(report["peak_rss_mb"].values()),
            frames=stages["frames"]["frames"], depth_size=tuple(stages["frames"]["depth_size"]),
            outputs=list(report.get("outputs", {"frames": "frames/", "cameras": "cameras.json"}).values()),
            sfm=_sfm(stages["sfm"]) if "sfm" in stages else None,
            pose_confidence=(flow.get("pose_confidence") or {}) if flow is not None else None,
            finetune=_finetune(stages["finetune"]) if "finetune" in stages else None,
            inbetween=InbetweenSummary(*(stages["inbetween"][k] for k in ("frames", "registered", "interpolated")))
            if "inbetween" in stages else None,
            machine=MachineSummary(machine["device"], machine.get("gpu"), machine.get("cpu"), machine.get("instruction_set"),
                                   machine.get("threads")) if machine else None,
            cpu_steal_share=report.get("cpu_steal_share", 0.0),
        )


def _sfm(sfm: dict) -> SfmSummary:
    focal = sfm.get("focal")
    return SfmSummary(sfm["registered"], sfm["points"], FocalCheck(**focal) if focal else None,
                      sfm.get("path_breaks", []), sfm.get("cut_off", []), sfm.get("poses", "colmap"),
                      sfm.get("colmap_failure"), sfm.get("flow_poses", {}).get("rotation_only", False))


def _finetune(ft: dict) -> FinetuneSummary:
    warm = next((h for h in ft["history"] if h["phase"] == "warm_start"), None)
    losses = lambda d: Losses(d["total"], d["spatial"], d["disparity"])
    return FinetuneSummary(
        ft["pairs"], ft["epoch_pairs"], ft["pairs_dropped"], losses(ft["initial"]), losses(ft["final"]),
        WarmStartSummary(warm["triangulated_fraction"], warm.get("restarts", 0), warm.get("lr_scale")) if warm else None,
        ft.get("training_dtype"))
