"""Language-guided adaptation declared before it runs (Sec. III-D, Algorithm 1): when instructions are
issued (``GuidanceSpec``), how M_t is summarised for the prompt (``PromptSpec``), which λ the regulator
may edit and how far (``EditableSet``, the gate), and the footprint the terrain class is read under.
``stages/`` builds an ``AdaptationSpec`` from the config once; the adaptive controller reads no config.
"""

from dataclasses import dataclass

from omegaconf import DictConfig

from pipeline.adapt.gate import EditableSet
from pipeline.errors import ConfigError

CLASSES = ("flat", "ascend", "descend")  # the terrain classes an instruction is issued for


@dataclass(frozen=True)
class PromptSpec:
    """The terrain summary of M_t (eq. 15a): height changes below ``edge_tolerance`` (m) between
    neighbouring bins are flat; the profile under the footprint every ``profile_stride`` bins."""

    edge_tolerance: float
    profile_stride: int

    @classmethod
    def from_config(cls, prompt: DictConfig) -> "PromptSpec":
        """``prompt``: ``adapt.prompt``."""
        spec = cls(float(prompt.edge_tolerance), int(prompt.profile_stride))
        if spec.edge_tolerance < 0 or spec.profile_stride < 1:
            raise ConfigError(f"adapt.prompt: edge_tolerance={spec.edge_tolerance} must be ≥ 0 and "
                              f"profile_stride={spec.profile_stride} ≥ 1")
        return spec


@dataclass(frozen=True)
class GuidanceSpec:
    """The operator's instructions: one per terrain class (``on_class``), issued at t = 0 and when a new
    class persists ``hold_cycles`` cycles, never while |pitch| > ``max_pitch_rad``; timed extras
    (``schedule``: (t, text), sorted); ``edits: false`` issues them without asking the regulator."""

    on_class: dict[str, str]
    schedule: tuple[tuple[float, str], ...]
    hold_cycles: int
    max_pitch_rad: float
    edits: bool

    @classmethod
    def from_config(cls, guidance: DictConfig) -> "GuidanceSpec":
        """``guidance``: ``controller.guidance``."""
        missing = set(CLASSES) - set(guidance.on_class)
        if missing:
            raise ConfigError(f"controller.guidance.on_class: no instruction for {sorted(missing)}")
        return cls({c: str(guidance.on_class[c]) for c in CLASSES},
                   tuple(sorted((float(e.at_s), str(e.text)) for e in guidance.schedule)),
                   int(guidance.hold_cycles), float(guidance.max_pitch_rad), bool(guidance.edits))


@dataclass(frozen=True)
class AdaptationSpec:
    """The adaptive NMPC's side of Algorithm 1: guidance, the prompt's terrain summary, the editable set S
    with the gate, and the footprint: the height sequence's spacing ``d_m``, the track length and the reach
    either side of the centre (half the wheel base plus a flipper)."""

    guidance: GuidanceSpec
    prompt: PromptSpec
    editable: EditableSet
    d_m: float
    track_length: float
    reach: float

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "AdaptationSpec":
        """``cfg``: the composed config (``controller.guidance``, ``adapt``, ``sim.sensing``, ``robot``)."""
        robot = cfg.robot
        return cls(GuidanceSpec.from_config(cfg.controller.guidance), PromptSpec.from_config(cfg.adapt.prompt),
                   EditableSet.from_config(cfg.adapt), float(cfg.sim.sensing.d_m), float(robot.track.wheel_base),
                   float(robot.track.wheel_base) / 2 + float(robot.flipper.length))
