"""Configuration of the SDL-MVS network; stored inside every checkpoint."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import SdlmvsError

PSS_MODES = ("off", "3d", "2d", "both")
INTERVALS = ("clid", "sid", "uniform")
COSTS = ("variance", "gwc")


@dataclass
class SDLMVSConfig:
    """Hyper-parameters of the three-stage cascade (stage 1 = 1/4 resolution, stage 3 = full).

    Defaults follow the paper (48/32/8 planes, loss weights 0.5/1/2, PSS in 3D and 2D, DHD with
    a deformable range and CLID intervals) with channel widths slimmed for CPU inference.
    The shipped ``default`` weights use ``pss_points=2, pss_stages=(1, 2)`` (see ``pss.py``).
    """

    planes: tuple[int, int, int] = (48, 32, 8)
    feature_channels: tuple[int, int, int] = (16, 8, 8)
    reg_channels: tuple[int, int, int] = (8, 4, 4)
    # PSS: which offsets are learned ("off" = plain homography warping, Cas-MVSNet).
    pss: str = "both"
    pss_stages: tuple[int, ...] = (1, 2, 3)  # stages that run PSS; the others warp plainly
    pss_points: int = 4
    pss_max_shift_px: float = 2.0       # bound of the 3D (u, v) offset, pixels of the stage
    pss_max_shift_planes: float = 1.0   # bound of the 3D depth offset, in local plane spacings
    pss_max_offset_px: float = 2.0      # bound of the 2D per-point offsets, pixels of the source
    pss_point_init_px: float = 1.0      # 2D points start at fixed random spots within this radius
    visibility: bool = False            # cost over the views that see each point (pss.py; ours)
    # Cost volume: the paper's variance over the views, or a group-wise correlation (pss.py)
    # with cost_groups channel groups per stage (the 3D U-Net then takes that many channels).
    cost: str = "variance"
    cost_groups: tuple[int, int, int] = (8, 4, 4)
    # DHD: range of stages 2 and 3 ("deformable" = D +- eta * sigma, else a fixed width).
    dhd_range: bool = True
    interval: str = "clid"
    eta: float = 2.0
    range_floor: tuple[float, float] = (1.0 / 96, 1.0 / 384)   # min half-width / (dmax - dmin)
    fixed_range: tuple[float, float] = (1.0 / 6, 1.0 / 48)     # fixed half-width / (dmax - dmin)
    loss_weights: tuple[float, float, float] = (0.5, 1.0, 2.0)
    seed: int = 0
    # Not in the paper (model/zncc.py): each stage in zncc_stages adds zncc_weight x the
    # sources' mean zncc_window ZNCC of the grey images, taken at zncc_upsample x the stage's
    # resolution (at most full: 4 = full for stages 1 and 2), to its regularised cost before
    # the softmax. 0: off. bench/zncc_prior.py, family-A crops: 2 x the resolution scored worse.
    zncc_weight: float = 0.0
    zncc_stages: tuple[int, ...] = (1, 2)
    zncc_window: int = 7
    zncc_upsample: int = 4
    # Not in the paper (model/tta.py): in eval mode, forward runs this many passes over the
    # views as shot, mirrored left-right, turned by 180 degrees, mirrored up-down (1-4), and
    # keeps each pixel's lowest-sigma depth. 1: one pass, as trained.
    test_passes: int = 1
    # Not in the paper (model/tta.py): in eval mode, each of test_passes also runs with every
    # view resized by each of these factors (sides rounded to the stride), and each pixel keeps
    # its lowest-sigma depth over all. (1,): the views as given, as trained.
    test_scales: tuple[float, ...] = (1.0,)

    def __post_init__(self):
        for name in ("planes", "feature_channels", "reg_channels", "loss_weights", "cost_groups"):
            value = tuple(getattr(self, name))
            if len(value) != 3:
                raise SdlmvsError(f"SDLMVSConfig.{name} needs 3 values (one per stage), got {value}")
            setattr(self, name, value)
        self.range_floor = tuple(self.range_floor)
        self.pss_stages = tuple(sorted(set(int(k) for k in self.pss_stages)))
        if not set(self.pss_stages) <= {1, 2, 3}:
            raise SdlmvsError(f"pss_stages must be stage numbers 1-3, got {self.pss_stages}")
        self.fixed_range = tuple(self.fixed_range)
        self.zncc_stages = tuple(sorted(set(int(k) for k in self.zncc_stages)))
        if not set(self.zncc_stages) <= {1, 2, 3}:
            raise SdlmvsError(f"zncc_stages must be stage numbers 1-3, got {self.zncc_stages}")
        if self.zncc_weight < 0 or self.zncc_window < 1 or self.zncc_window % 2 == 0 or self.zncc_upsample < 1:
            raise SdlmvsError("zncc_weight must be >= 0, zncc_window odd and zncc_upsample >= 1")
        if self.test_passes not in (1, 2, 3, 4):
            raise SdlmvsError(f"test_passes must be 1-4, got {self.test_passes}")
        self.test_scales = tuple(float(x) for x in self.test_scales)
        if not self.test_scales or not all(0.25 <= x <= 4.0 for x in self.test_scales):
            raise SdlmvsError(f"test_scales must be factors in [0.25, 4], got {self.test_scales}")
        if self.pss not in PSS_MODES:
            raise SdlmvsError(f"pss must be one of {PSS_MODES}, got {self.pss!r}")
        if self.interval not in INTERVALS:
            raise SdlmvsError(f"interval must be one of {INTERVALS}, got {self.interval!r}")
        if any(p < 4 or p % 4 for p in self.planes):
            # the 3D U-Net halves the depth axis twice
            raise SdlmvsError(f"planes per stage must be multiples of 4, got {self.planes}")
        if self.pss_points < 1:
            raise SdlmvsError("pss_points must be >= 1")
        if self.cost not in COSTS:
            raise SdlmvsError(f"cost must be one of {COSTS}, got {self.cost!r}")
        if self.cost == "gwc":
            if any(g < 1 or c % g for g, c in zip(self.cost_groups, self.feature_channels)):
                raise SdlmvsError(f"cost_groups {self.cost_groups} must divide feature_channels "
                                  f"{self.feature_channels}")
            if self.visibility:
                raise SdlmvsError("cost='gwc' is implemented without visibility (an unseen sample "
                                  "already correlates to zero)")

    def correlation_groups(self, stage: int) -> int | None:
        """Channel groups of stage ``stage``'s (0-based) correlation cost; None for variance."""
        return self.cost_groups[stage] if self.cost == "gwc" else None

    def cost_channels(self, stage: int) -> int:
        """Channels of stage ``stage``'s (0-based) cost volume, the 3D U-Net's input."""
        return self.correlation_groups(stage) or self.feature_channels[stage]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SDLMVSConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise SdlmvsError(f"checkpoint config has unknown keys {sorted(unknown)} (newer version?)")
        return cls(**d)
