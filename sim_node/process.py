"""Reduced-order model of the axisymmetric cup deep-drawing press (pure numpy, no ROS).

The model integrates an incremental flange-drawing analysis in the spirit of Siebel over many
punch-stroke sub-steps per control stage, for ``n`` episodes at once (all state is ``(n,)`` or
``(n, M)`` numpy arrays):

* flange: outer radius ``R_o`` and the original radius ``rho_e`` of the material now at the die entry;
  thickening from hoop compression (``t = s0 * sqrt(rho / r)``) partly suppressed by the blank-holder
  force, which gives the blank-holder lift;
* drawing force (meridional wall tension) at the die entry:
  ``T_d = [2 pi r_e s_e c_fl sigma_fm ln(R_o / r_e) + 2 mu F_BH] exp(mu pi / 2) + F_bend``;
* the drawn cup as ``M`` material elements (rings on the punch radius, formed first, and wall slots
  filled by material leaving the die radius), each with its own thickness and strain history;
  strain-rate-free plane-strain plastic flow: an element stretches until its load capacity
  ``2 pi r s(eps) (2/sqrt3) b sigma_eff(eps)`` equals its tension; beyond the capacity maximum
  (Considere) it tears, which fails the episode;
* volume conservation splits each punch increment between wall stretching and flange draw-in (the
  geometric surface growth ``dA_geo(h)`` of the cup profile is exact for the rigid tool geometry);
* punch force ``F_y = T sin(beta(h))`` with ``beta`` the profile angle of the free span.

See docs/simulator.md for equations and calibration, docs/decisions/simulator.md for choices.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN, N_ACTIONS, N_STAGES
from morl_interfaces.facts import OBJECTIVES as REWARD_FIELDS
from morl_interfaces.facts import OBSERVATION_VALUE_FIELDS as OBSERVATION_FIELDS

_SQRT3_2 = math.sqrt(3.0) / 2.0  # plane strain: |thickness strain| = (sqrt3/2) * equivalent strain
_PLANE_STRAIN_FACTOR = 2.0 / math.sqrt(3.0)  # plane-strain yield stress / uniaxial flow stress


class ConfigError(ValueError):
    """An invalid, unknown or missing configuration entry (the message names the key)."""


# ----------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class GeometryConfig:
    """Tool and blank geometry in mm (axisymmetric, rigid tools)."""

    blank_radius_mm: float = 40.0
    sheet_thickness_mm: float = 2.5
    punch_radius_mm: float = 20.0
    punch_edge_radius_mm: float = 6.0
    die_opening_radius_mm: float = 22.5
    die_edge_radius_mm: float = 6.0


@dataclass(frozen=True)
class MaterialConfig:
    """Ludwik flow curve sigma_f = yield + hardening * eps^exponent (MPa)."""

    yield_stress_MPa: float = 410.0
    hardening_MPa: float = 480.0
    hardening_exponent: float = 0.45


@dataclass(frozen=True)
class ScheduleConfig:
    """BHF actions and the displacement-controlled stroke."""

    bhf_levels_kN: tuple[float, ...] = DEFAULT_BHF_LEVELS_KN
    prestage_bhf_kN: float = 10.0
    stroke_mm: tuple[float, ...] = (2.0, 7.0, 13.0, 19.0, 25.0)


@dataclass(frozen=True)
class FrictionConfig:
    """mu = ceil(scale * Beta(alpha, beta) / step) * step, clipped to levels step .. n_levels * step."""

    alpha: float = 3.0
    beta: float = 15.0
    scale: float = 0.14
    step: float = 0.014
    n_levels: int = 10


@dataclass(frozen=True)
class NoiseConfig:
    """Additive Gaussian noise, sigma = fraction * value range of the observable (seed paper)."""

    punch_force_fraction: float = 0.005
    blank_infeed_fraction: float = 0.005
    bh_offset_fraction: float = 0.0025


@dataclass(frozen=True)
class RewardConfig:
    """Reference reward bounds (mm) and the [0, scale] range of both reward terms."""

    draw_in_best_mm: float = 9.09
    draw_in_worst_mm: float = 10.74
    thickness_worst_mm: float = 1.85
    thickness_best_mm: float = 2.13
    scale: float = 10.0


@dataclass(frozen=True)
class FailureConfig:
    """When a part counts as failed (zero reward), the same for the fast model and the FE backend.

    max_thinning: a wall thinner than (1 - max_thinning) * sheet thickness is torn (the FE material has
      no damage model, so necking shows as thinning). Besides, no part is intact whose punch force
      exceeded the cup's tearing load (`tearing_load_N`): beyond it the wall cannot carry the draw.
    """

    max_thinning: float = 0.35


@dataclass(frozen=True)
class ObservationRangesConfig:
    """Value range (low, high) of each raw observable: noise sigma and learner normalization."""

    punch_force_N: tuple[float, float] = (0.0, 141450.0)
    blank_infeed_mm: tuple[float, float] = (0.0, 3.7)
    bh_offset_mm: tuple[float, float] = (0.0, 0.25)
    bhf_applied_kN: tuple[float, float] = (0.0, 140.0)


@dataclass(frozen=True)
class ObservationBiasConfig:
    """The fast model's systematic error on its observables against the reference process, per stage
    (1-5, in the observable's units): reference minus model, added to every observation the model
    reports (a model-discrepancy term; `morl-fe-validate --observation-bias-out` fits it to CalculiX).
    Observation only: the physics, the failure verdict and the rewards do not see it."""

    punch_force_N: tuple[float, ...] = (-2028.84, 7209.86, -9092.41, -6677.48, -5078.84)
    blank_infeed_mm: tuple[float, ...] = (0.00972251, 0.0148203, 0.274862, -0.0906683, -0.114093)
    bh_offset_mm: tuple[float, ...] = (0.00056235, -0.00175868, 0.00152149, -0.0251946, 0.0128284)


@dataclass(frozen=True)
class CalibrationConfig:
    """Empirical coefficients of the reduced model: the ones an FE calibration fits.

    flange_resistance_factor: Siebel's 1.1 on sigma_fm ln(R_o/r_e) (shear/friction-free flange work).
    bending_factor: multiplies Siebel's bending+unbending term sigma_f s / (2 r_die_edge).
    bending_under_tension_factor: load capacity, relative to a straight wall ring, of the ring in the
      middle of the punch radius wrap (bending under tension lowers the membrane force at which it
      yields); the weakening tapers as sin(2 phi) to none at the arc's tangent points.
    punch_arc_load_transfer_per_rad: tension lost per radian of wrap on the punch radius to the punch
      contact (on top of Coulomb friction mu), so rings deeper on the radius carry less tension.
    contact_support_MPa: linear strain hardening added to the flow curve of stretched rings
      (through-thickness contact pressure and punch friction stabilise thinning beyond Considere).
    thickening_suppression_kN: BHF at which flange thickening is halved (t - s0 scales 1/(1+F/F_ref)).
    thickening_friction_factor: k in the suppression's friction share, 1 / (1 + F (1 + k mu) / F_ref): the
      holder's friction adds radial tension to the flange, which shifts its strain from thickening to
      radial stretching (0 = the BHF alone).
    stroke_offset_mm: punch travel taken up before the blank conforms to the tools (elastic/seating).
    depth_factor: cup depth gained per mm of punch travel beyond the offset (tool/press compliance and
      the blank not conforming fully to the tool profile).
    holder_lift_factor: blank-holder offset per mm of rim thickening (the flange tilts under a light
      holder, lifting it more than its mean thickening; 1 = the thickening alone). Observation only.
    flange_thickening_factor: free flange thickening relative to hoop compression's s0 (sqrt(rho/r) - 1)
      (1 = pure hoop compression; above 1 the flange's apparent thickness includes tilting and bulging
      under a light holder, which the volume bookkeeping turns into draw-in).
    hinge_bending_factor: punch load of the two plastic hinges (punch and die edge) of the inclined free
      span, 2 * 2 pi r_wall M_p / (horizontal span), M_p = (2/sqrt3) sigma_y s0^2 / 4, transmitted as
      cos(beta): the bending load before a wall exists (0 = membrane load only). Observation only.
    flange_tilt_mm: blank-holder lift of a flange tilted about the die edge under a light holder, at zero
      BHF (0 = no tilt). The tilt forms while the flange is first bent over the die edge, at the rate
      flange_tilt_mm exp(-BHF / flange_tilt_bhf_kN) exp(-h / flange_tilt_stroke_mm) / flange_tilt_stroke_mm
      per mm of stroke h, and a firmer holder flattens it to flange_tilt_mm exp(-BHF / flange_tilt_bhf_kN).
      Observation only.
    flange_tilt_bhf_kN: BHF over which the tilt decays by a factor e.
    flange_tilt_stroke_mm: stroke over which the forming of the tilt decays by a factor e.
    holder_lift_pressure_exponent: k in the rim lift's suppression force F (A0 / A)^k, A the flange's
      area under the holder (A0 at the start): 0 = the force alone, 1 = the holder's mean pressure (a
      narrowing flange late in the stroke is pressed harder by the same BHF). Observation only.
    holder_lift_memory: share of the rim's lift that is plastic: each thickening increment suppressed by
      the BHF it formed under and kept when the BHF rises (0 = all elastic, following the present BHF).
      Observation only.
    holder_seating_mm: elastic seating of the holder at 100 kN (penalty contact and sheet compression:
      the holder sinks below the sheet's free surface in proportion to the BHF). Observation only.
    die_bending_onset_deg: free-span angle beta up to which the bending term grows linearly from zero
      (the sheet conforms to the die radius gradually; 0 = Siebel's full term from the first mm).
    contact_friction_factor: effective friction of the holder and die contact relative to the Coulomb
      coefficient mu, in the drawing force's friction terms 2 (f mu) BHF and exp((f mu) pi / 2) (1 = the
      nominal forms; the contact pressure concentrates on the thickened rim and the die edge).
    flange_thickening_memory: share of the flange's thickening that is plastic in the draw-in bookkeeping:
      each increment of free thickening suppressed by the BHF it formed under and kept when the BHF rises
      (0 = the mean flange thickness follows the present BHF; 1 = a flange thickened under a light holder
      stays thick under a firm one, so the rim sits further in).
    holder_lift_suppression_exponent: p in the rim lift's suppression 1 / (1 + BHF / F_l)^p (1 = the
      flange's hyperbolic form; large p with F_l = p F_e tends to exp(-BHF / F_e)). Observation only.
    holder_lift_suppression_kN: F_l, BHF at which the rim thickening that lifts the holder is halved (the
      holder bears on the thickest ring, the rim, so its pressure flattens the rim more than the flange's
      mean thickness, whose suppression is thickening_suppression_kN). Observation only.
    """

    flange_resistance_factor: float = 0.801024
    bending_factor: float = 2.4304
    bending_under_tension_factor: float = 0.634504
    contact_support_MPa: float = 858.91
    punch_arc_load_transfer_per_rad: float = 0.0226521
    thickening_suppression_kN: float = 18.6431
    stroke_offset_mm: float = 1.76256
    depth_factor: float = 0.967928
    holder_lift_factor: float = 0.3513
    flange_thickening_factor: float = 3.97661
    hinge_bending_factor: float = 2.1305
    flange_tilt_mm: float = 1.0
    flange_tilt_bhf_kN: float = 8.36578
    flange_tilt_stroke_mm: float = 4.88934
    holder_seating_mm: float = 0.00173131
    holder_lift_memory: float = 0.414992
    holder_lift_pressure_exponent: float = 0.741111
    holder_lift_suppression_kN: float = 1972.13
    holder_lift_suppression_exponent: float = 5.83648
    die_bending_onset_deg: float = 40.4874
    contact_friction_factor: float = 1.12336
    flange_thickening_memory: float = 0.0
    thickening_friction_factor: float = 0.0


@dataclass(frozen=True)
class NumericsConfig:
    """Discretisation: sub-step length, rings on the punch radius, wall slots."""

    substep_mm: float = 0.5
    punch_radius_elements: int = 16
    wall_elements: int = 5


_SECTIONS: dict[str, type] = {}


@dataclass(frozen=True)
class ProcessConfig:
    """The whole typed process configuration; YAML/dict overrides via :meth:`from_dict`."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    failure: FailureConfig = field(default_factory=FailureConfig)
    observation_ranges: ObservationRangesConfig = field(default_factory=ObservationRangesConfig)
    observation_bias: ObservationBiasConfig = field(default_factory=ObservationBiasConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    numerics: NumericsConfig = field(default_factory=NumericsConfig)

    def __post_init__(self) -> None:
        _validate(self)

    # convenience views used across the project
    @property
    def bhf_levels_kN(self) -> np.ndarray:
        return np.asarray(self.schedule.bhf_levels_kN, dtype=float)

    @property
    def stroke_mm(self) -> np.ndarray:
        return np.asarray(self.schedule.stroke_mm, dtype=float)

    @property
    def friction_levels(self) -> np.ndarray:
        f = self.friction
        return f.step * np.arange(1, f.n_levels + 1)

    @property
    def thickness_limit_mm(self) -> float:
        """A wall thinner than this is torn (`failure.max_thinning` of the sheet)."""
        return (1.0 - self.failure.max_thinning) * self.geometry.sheet_thickness_mm

    @property
    def tearing_load_N(self) -> float:
        """The cup wall's load capacity (`tearing_load_N` of this geometry and material)."""
        g, m = self.geometry, self.material
        return tearing_load_N(g.punch_radius_mm, g.sheet_thickness_mm, m.yield_stress_MPa, m.hardening_MPa,
                              m.hardening_exponent)

    @property
    def observation_range_array(self) -> np.ndarray:
        """(4, 2) array of (low, high) per observable in OBSERVATION_FIELDS order."""
        return np.array([getattr(self.observation_ranges, k) for k in OBSERVATION_FIELDS], dtype=float)

    @property
    def observation_bias_array(self) -> np.ndarray:
        """(5, 4) array: the `observation_bias` of each stage 1-5 in OBSERVATION_FIELDS order (none on the BHF)."""
        b = self.observation_bias
        return np.stack([b.punch_force_N, b.blank_infeed_mm, b.bh_offset_mm, (0.0,) * N_STAGES], axis=1)

    def without_observation_bias(self) -> ProcessConfig:
        """The same process whose model reports its observations with no bias."""
        zero = (0.0,) * N_STAGES
        return dataclasses.replace(self, observation_bias=ObservationBiasConfig(zero, zero, zero))

    @property
    def noise_sigma(self) -> np.ndarray:
        """(4,) noise sigma per observable (the applied BHF is known exactly)."""
        span = np.diff(self.observation_range_array, axis=1)[:, 0]
        n = self.noise
        return span * np.array([n.punch_force_fraction, n.blank_infeed_fraction, n.bh_offset_fraction, 0.0])

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> ProcessConfig:
        """Defaults overridden by ``data`` (nested sections); unknown keys raise ConfigError."""
        data = {} if data is None else data
        if not isinstance(data, Mapping):
            raise ConfigError(f"process config must be a mapping, got {type(data).__name__}")
        kwargs = {}
        for key, value in data.items():
            if key not in _SECTIONS:
                raise ConfigError(f"unknown process config section {key!r} (known: {sorted(_SECTIONS)})")
            kwargs[key] = _build_section(key, _SECTIONS[key], value)
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path: str | Path) -> ProcessConfig:
        """Read a YAML file holding the sections at top level (or under a ``process:`` key)."""
        import yaml

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"process config file not found: {path}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read process config {path}: {exc}") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"process config {path} is not valid YAML: {exc}") from None
        if isinstance(data, Mapping) and set(data) == {"process"}:
            data = data["process"]
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (tuples as lists) that :meth:`from_dict` reads back."""
        out: dict[str, dict[str, Any]] = {}
        for name in _SECTIONS:
            section = getattr(self, name)
            out[name] = {f.name: _plain(getattr(section, f.name)) for f in dataclasses.fields(section)}
        return out


for _f in dataclasses.fields(ProcessConfig):
    _SECTIONS[_f.name] = _f.default_factory  # type: ignore[assignment]


def _plain(value: Any) -> Any:
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


def _build_section(name: str, section_cls: type, value: Any) -> Any:
    if not isinstance(value, Mapping):
        raise ConfigError(f"process config section {name!r} must be a mapping, got {type(value).__name__}")
    fields_by_name = {f.name: f for f in dataclasses.fields(section_cls)}
    kwargs = {}
    for key, raw in value.items():
        if key not in fields_by_name:
            raise ConfigError(f"unknown key {name}.{key} (known: {sorted(fields_by_name)})")
        default = getattr(section_cls(), key)
        kwargs[key] = _coerce(f"{name}.{key}", raw, default)
    return section_cls(**kwargs)


def _coerce(key: str, raw: Any, default: Any) -> Any:
    try:
        if isinstance(default, tuple):
            if isinstance(raw, (str, bytes)) or not hasattr(raw, "__iter__"):
                raise TypeError
            return tuple(float(v) for v in raw)
        if isinstance(default, bool):
            return bool(raw)
        if isinstance(default, int):
            if isinstance(raw, float) and not raw.is_integer():
                raise TypeError
            return int(raw)
        return float(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: cannot read {raw!r} as {type(default).__name__}") from None


def _require(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{key}: {message}")


def _validate(cfg: ProcessConfig) -> None:
    for name in _SECTIONS:
        section = getattr(cfg, name)
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            values = value if isinstance(value, tuple) else (value,)
            _require(all(math.isfinite(v) for v in values), f"{name}.{f.name}", f"must be finite, got {value}")
    g, s, fr, r, c, nu = cfg.geometry, cfg.schedule, cfg.friction, cfg.reward, cfg.calibration, cfg.numerics
    for f in dataclasses.fields(g):
        _require(getattr(g, f.name) > 0, f"geometry.{f.name}", "must be > 0")
    _require(g.die_opening_radius_mm > g.punch_radius_mm, "geometry.die_opening_radius_mm",
             "must exceed punch_radius_mm")
    _require(g.punch_edge_radius_mm < g.punch_radius_mm, "geometry.punch_edge_radius_mm",
             "must be below punch_radius_mm")
    _require(g.blank_radius_mm > g.die_opening_radius_mm + g.die_edge_radius_mm + 1.0, "geometry.blank_radius_mm",
             "blank must reach beyond the die edge")
    m = cfg.material
    _require(m.yield_stress_MPa > 0, "material.yield_stress_MPa", "must be > 0")
    _require(m.hardening_MPa >= 0, "material.hardening_MPa", "must be >= 0")
    _require(0 < m.hardening_exponent <= 1, "material.hardening_exponent", "must be in (0, 1]")
    _require(len(s.bhf_levels_kN) == N_ACTIONS, "schedule.bhf_levels_kN", f"needs {N_ACTIONS} levels")
    _require(all(v > 0 for v in s.bhf_levels_kN), "schedule.bhf_levels_kN", "must be > 0")
    _require(s.prestage_bhf_kN >= 0, "schedule.prestage_bhf_kN", "must be >= 0")
    _require(len(s.stroke_mm) == N_STAGES, "schedule.stroke_mm", f"needs {N_STAGES} cumulative stage ends")
    _require(all(b > a for a, b in zip((0.0,) + s.stroke_mm, s.stroke_mm, strict=False)), "schedule.stroke_mm",
             "must be strictly increasing and > 0")
    for f in dataclasses.fields(cfg.observation_bias):
        _require(len(getattr(cfg.observation_bias, f.name)) == N_STAGES, f"observation_bias.{f.name}",
                 f"needs one value per stage ({N_STAGES})")
    _require(fr.alpha > 0 and fr.beta > 0, "friction.alpha/beta", "must be > 0")
    _require(fr.scale > 0 and fr.step > 0, "friction.scale/step", "must be > 0")
    _require(fr.n_levels >= 1, "friction.n_levels", "must be >= 1")
    for f in dataclasses.fields(cfg.noise):
        _require(getattr(cfg.noise, f.name) >= 0, f"noise.{f.name}", "must be >= 0")
    _require(r.draw_in_worst_mm > r.draw_in_best_mm, "reward.draw_in_worst_mm", "must exceed draw_in_best_mm")
    _require(r.thickness_best_mm > r.thickness_worst_mm, "reward.thickness_best_mm",
             "must exceed thickness_worst_mm")
    _require(r.scale > 0, "reward.scale", "must be > 0")
    _require(0 < cfg.failure.max_thinning < 1, "failure.max_thinning", "must be in (0, 1)")
    for f in dataclasses.fields(cfg.observation_ranges):
        lo, hi = (tuple(getattr(cfg.observation_ranges, f.name)) + (None, None))[:2]
        _require(len(getattr(cfg.observation_ranges, f.name)) == 2 and hi is not None and hi > lo,
                 f"observation_ranges.{f.name}", "must be (low, high) with high > low")
    _require(c.flange_resistance_factor > 0, "calibration.flange_resistance_factor", "must be > 0")
    _require(c.bending_factor >= 0, "calibration.bending_factor", "must be >= 0")
    _require(0 < c.bending_under_tension_factor <= 1, "calibration.bending_under_tension_factor",
             "must be in (0, 1]")
    _require(c.contact_support_MPa >= 0, "calibration.contact_support_MPa", "must be >= 0")
    _require(c.punch_arc_load_transfer_per_rad >= 0, "calibration.punch_arc_load_transfer_per_rad", "must be >= 0")
    _require(c.thickening_suppression_kN > 0, "calibration.thickening_suppression_kN", "must be > 0")
    _require(0 <= c.stroke_offset_mm < s.stroke_mm[0], "calibration.stroke_offset_mm",
             "must be in [0, first stage end)")
    _require(0.5 <= c.depth_factor <= 1.0, "calibration.depth_factor", "must be in [0.5, 1]")
    _require(0 < c.holder_lift_factor <= 10, "calibration.holder_lift_factor", "must be in (0, 10]")
    _require(0 <= c.flange_thickening_factor <= 10, "calibration.flange_thickening_factor", "must be in [0, 10]")
    _require(0 <= c.hinge_bending_factor <= 10, "calibration.hinge_bending_factor", "must be in [0, 10]")
    _require(0 <= c.flange_tilt_mm <= 5, "calibration.flange_tilt_mm", "must be in [0, 5]")
    _require(c.flange_tilt_bhf_kN > 0, "calibration.flange_tilt_bhf_kN", "must be > 0")
    _require(c.flange_tilt_stroke_mm > 0, "calibration.flange_tilt_stroke_mm", "must be > 0")
    _require(0 <= c.holder_seating_mm <= 1, "calibration.holder_seating_mm", "must be in [0, 1]")
    _require(0 <= c.holder_lift_memory <= 1, "calibration.holder_lift_memory", "must be in [0, 1]")
    _require(0 <= c.flange_thickening_memory <= 1, "calibration.flange_thickening_memory", "must be in [0, 1]")
    _require(0 <= c.holder_lift_pressure_exponent <= 3, "calibration.holder_lift_pressure_exponent",
             "must be in [0, 3]")
    _require(c.holder_lift_suppression_kN > 0, "calibration.holder_lift_suppression_kN", "must be > 0")
    _require(0 < c.holder_lift_suppression_exponent <= 100, "calibration.holder_lift_suppression_exponent",
             "must be in (0, 100]")
    _require(0 <= c.die_bending_onset_deg <= 90, "calibration.die_bending_onset_deg", "must be in [0, 90]")
    _require(c.contact_friction_factor > 0, "calibration.contact_friction_factor", "must be > 0")
    _require(0 <= c.thickening_friction_factor <= 1000, "calibration.thickening_friction_factor",
             "must be in [0, 1000]")
    _require(0 < nu.substep_mm <= 5, "numerics.substep_mm", "must be in (0, 5]")
    _require(nu.punch_radius_elements >= 1, "numerics.punch_radius_elements", "must be >= 1")
    _require(nu.wall_elements >= 2, "numerics.wall_elements", "must be >= 2")


def sample_friction(config: ProcessConfig | None, rng: np.random.Generator, n: int) -> np.ndarray:
    """n friction coefficients from the configured binned, scaled Beta distribution."""
    f = (config or ProcessConfig()).friction
    raw = f.scale * rng.beta(f.alpha, f.beta, size=int(n))
    level = np.clip(np.ceil(raw / f.step - 1e-12), 1, f.n_levels)
    return level * f.step


def friction_level_probabilities(config: ProcessConfig | None = None) -> np.ndarray:
    """Probability of each friction level under the configured distribution (sums to 1)."""
    from scipy.special import betainc  # regularized incomplete beta = Beta CDF

    f = (config or ProcessConfig()).friction
    edges = np.arange(0, f.n_levels + 1) * f.step / f.scale
    edges[-1] = max(edges[-1], 1.0)  # the last level takes all mass above (clipping)
    cdf = betainc(f.alpha, f.beta, np.clip(edges, 0, 1))
    p = np.diff(cdf)
    return p / p.sum()


# --------------------------------------------------------------------------------------- failure
def uniform_strain(yield_stress_MPa: float, hardening_MPa: float, hardening_exponent: float) -> float:
    """True strain at the tensile strength of the Ludwik curve: where d sigma / d eps = sigma (Considere)."""
    a, b, n = float(yield_stress_MPa), float(hardening_MPa), float(hardening_exponent)

    def slope_excess(eps: float) -> float:
        return b * n * eps ** (n - 1.0) - (a + b * eps ** n)

    low, high = 1e-12, 10.0
    if b <= 0 or slope_excess(low) <= 0:  # no hardening to outrun the shrinking section: necks at once
        return 0.0
    if slope_excess(high) > 0:
        return high
    from scipy.optimize import brentq

    return float(brentq(slope_excess, low, high, xtol=1e-12))


def tearing_load_N(punch_radius_mm: float, sheet_thickness_mm: float, yield_stress_MPa: float,
                   hardening_MPa: float, hardening_exponent: float) -> float:
    """The most the cup wall can carry: pi * mean wall diameter * sheet thickness * tensile strength,
    Rm = sigma(eps_u) exp(-eps_u) the engineering stress at the uniform strain (176.5 kN here)."""
    eps_u = uniform_strain(yield_stress_MPa, hardening_MPa, hardening_exponent)
    strength = (yield_stress_MPa + hardening_MPa * eps_u ** hardening_exponent) * math.exp(-eps_u)
    return math.pi * (2.0 * punch_radius_mm + sheet_thickness_mm) * sheet_thickness_mm * strength


def failed_parts(min_thickness_mm: Any, peak_punch_force_N: Any, thickness_limit_mm: float,
                 tearing_load: float) -> np.ndarray:
    """The project's one failure criterion (both backends): the wall thinned below the limit, or the
    punch force exceeded the tearing load. NaN measures (an unsolved part) count as failed."""
    thin = np.atleast_1d(np.asarray(min_thickness_mm, dtype=float))
    peak = np.atleast_1d(np.asarray(peak_punch_force_N, dtype=float))
    with np.errstate(invalid="ignore"):
        return ~(thin >= thickness_limit_mm) | ~(peak <= tearing_load)


def failure_message(min_thickness_mm: float, peak_punch_force_N: float, thickness_limit_mm: float,
                    tearing_load: float) -> str:
    """Why `failed_parts` fails one part, in a line ('' when it does not)."""
    reasons = []
    if not min_thickness_mm >= thickness_limit_mm:
        reasons.append(f"wall thinned to {min_thickness_mm:.3f} mm, below the failure limit "
                       f"{thickness_limit_mm:.3f} mm")
    if not peak_punch_force_N <= tearing_load:
        reasons.append(f"punch force {peak_punch_force_N / 1e3:.1f} kN above the tearing load "
                       f"{tearing_load / 1e3:.1f} kN")
    return "; ".join(reasons)


# ------------------------------------------------------------------------------------- mechanics
class _Model:
    """Precomputed, config-dependent tables shared by all episodes."""

    def __init__(self, cfg: ProcessConfig) -> None:
        self.cfg = cfg
        self.observation_bias = cfg.observation_bias_array
        g, m, c, nu = cfg.geometry, cfg.material, cfg.calibration, cfg.numerics
        s0 = g.sheet_thickness_mm
        self.s0 = s0
        self.R0 = g.blank_radius_mm
        self.r_flat = g.punch_radius_mm - g.punch_edge_radius_mm  # end of the flat punch face
        self.a_p = g.punch_edge_radius_mm + s0 / 2  # mid-surface radius on the punch edge
        self.a_d = g.die_edge_radius_mm + s0 / 2  # mid-surface radius on the die edge
        self.r_e = g.die_opening_radius_mm + g.die_edge_radius_mm  # die entry (flange inner edge)
        self.dx = self.r_e - self.r_flat  # horizontal distance of the two arc centres
        self.r_w = 0.5 * (self.r_flat + self.a_p + self.r_e - self.a_d)  # wall mid-surface radius
        # --- flow curve and normalised ring capacity G(eps) = exp(-(sqrt3/2) eps) sigma_eff(eps)
        eps = np.linspace(0.0, 1.5, 3001)
        sig = self.flow_stress(eps) + c.contact_support_MPa * eps
        G = np.exp(-_SQRT3_2 * eps) * sig
        i_max = int(np.argmax(G))
        self.eps_table, self.G_table = eps, G
        self.eps_rise, self.G_rise = eps[: i_max + 1], G[: i_max + 1]
        self.G_max, self.eps_instability = float(G[i_max]), float(eps[i_max])
        self.tearing_load, self.thickness_limit = cfg.tearing_load_N, cfg.thickness_limit_mm
        # inverse on a uniform grid of G (fast lookup): exp((sqrt3/2) eps) as a function of G
        self.g_lo, n_inv = float(G[0]), 4096
        g_grid = np.linspace(self.g_lo, self.G_max, n_inv)
        self.inv_dg = (n_inv - 1) / (self.G_max - self.g_lo)
        self.E_of_g = np.exp(_SQRT3_2 * np.interp(g_grid, self.G_rise, self.eps_rise))
        # --- rings: punch-radius rings (angles phi from bottom to wall) then wall slots
        n_p, n_w = nu.punch_radius_elements, nu.wall_elements
        phi_edges = np.linspace(0.0, math.pi / 2, n_p + 1)
        phi = 0.5 * (phi_edges[1:] + phi_edges[:-1])
        radius = np.concatenate([self.r_flat + self.a_p * np.sin(phi), np.full(n_w, self.r_w)])
        # tension reaching a punch-radius ring: reduced by punch friction over the remaining wrap
        self.wrap_to_wall = np.concatenate([math.pi / 2 - phi, np.zeros(n_w)])
        # bending under tension weakens the rings most in the middle of the wrap, not at its tangents
        weakening = (1.0 - c.bending_under_tension_factor) * np.sin(2.0 * phi)
        strength = np.concatenate([1.0 - weakening, np.ones(n_w)])
        # capacity per unit thickness and unit G
        self.capacity_base = 2 * math.pi * radius * _PLANE_STRAIN_FACTOR * strength
        area_p = 2 * math.pi * self.a_p * (self.r_flat * np.diff(phi_edges)
                                            - self.a_p * np.diff(np.cos(phi_edges)))
        free_span = self.profile_area(0.0) - math.pi * self.r_flat ** 2
        self.initial_area = np.concatenate([area_p, [max(free_span - area_p.sum(), 0.0)], np.zeros(n_w - 1)])
        self.n_rings, self.n_punch_rings = n_p + n_w, n_p
        # --- stroke sub-steps per stage and the geometry along them
        ends = np.concatenate([[0.0], cfg.stroke_mm])
        self.substeps = [max(1, int(math.ceil((b - a) / nu.substep_mm - 1e-9)))
                         for a, b in zip(ends[:-1], ends[1:], strict=True)]
        self.stage_h = [np.linspace(a, b, k + 1) for a, b, k in zip(ends[:-1], ends[1:], self.substeps, strict=True)]
        self.wall_slot_width = cfg.stroke_mm[-1] / (n_w - 1)
        # share of Siebel's bending term in force on each sub-step (mid-step span angle)
        onset = math.radians(c.die_bending_onset_deg)
        self.bending_onset = [np.ones(len(h) - 1) if onset == 0 else
                              np.minimum(1.0, self.beta(0.5 * (h[1:] + h[:-1])) / onset) for h in self.stage_h]
        self.flange_area0 = math.pi * (self.R0 ** 2 - self.r_e ** 2)  # under the holder at the start
        self._radius_lookups: dict[float, Any] = {}  # radius_at_area per stroke
        # two plastic hinges of the free span: moment 2 * 2 pi r_w M_p over the horizontal lever dx
        plastic_moment = _PLANE_STRAIN_FACTOR * m.yield_stress_MPa * s0 ** 2 / 4.0  # N mm per mm
        self.hinge_load_N = c.hinge_bending_factor * 2.0 * 2 * math.pi * self.r_w * plastic_moment / self.dx

    def capacity_level(self, eps: np.ndarray) -> np.ndarray:
        """Normalised ring capacity G(eps) = exp(-(sqrt3/2) eps) sigma_eff(eps)."""
        return np.exp(-_SQRT3_2 * eps) * (self.flow_stress(eps) + self.cfg.calibration.contact_support_MPa * eps)

    def E_lookup(self, g: np.ndarray) -> np.ndarray:
        """exp((sqrt3/2) eps) of the rising-branch strain at which the capacity level equals g."""
        x = np.clip((g - self.g_lo) * self.inv_dg, 0.0, self.E_of_g.size - 1.000001)
        i = x.astype(np.intp)
        f = x - i
        tab = self.E_of_g
        return tab[i] * (1.0 - f) + tab[i + 1] * f

    def flow_stress(self, eps: np.ndarray) -> np.ndarray:
        m = self.cfg.material
        return m.yield_stress_MPa + m.hardening_MPa * np.power(np.maximum(eps, 0.0), m.hardening_exponent)

    def punch_force(self, tension: np.ndarray, h: np.ndarray | float) -> np.ndarray:
        """Punch load (N): the wall tension's vertical component plus the hinge bending load."""
        b = self.beta(h)
        return tension * np.sin(b) + self.hinge_load_N * np.cos(b)

    def rim_free_thickening(self, rim_radius: np.ndarray) -> np.ndarray:
        """Thickening (mm) of the rim material at `rim_radius` without a holder."""
        return _free_thickening(self, np.full_like(rim_radius, self.R0), rim_radius)

    def rim_suppression(self, bhf_kN: np.ndarray, rim_radius: np.ndarray) -> np.ndarray:
        """Share of the rim's free thickening left under the holder: 1 / (1 + F_eff / F_l)^p, with the
        force scaled by the holder's contact pressure, F_eff = F (A0 / A)^k (A the flange's area)."""
        c = self.cfg.calibration
        force = bhf_kN
        if c.holder_lift_pressure_exponent != 0:
            width_floor = math.pi * ((self.r_e + self.s0) ** 2 - self.r_e ** 2)  # a rim one sheet thick wide
            area = np.maximum(math.pi * (rim_radius ** 2 - self.r_e ** 2), width_floor)
            force = bhf_kN * (self.flange_area0 / area) ** c.holder_lift_pressure_exponent
        return (1.0 + force / c.holder_lift_suppression_kN) ** -c.holder_lift_suppression_exponent

    def holder_lift(self, rim_radius: np.ndarray, bhf_kN: np.ndarray, tilt_mm: np.ndarray,
                    kept_mm: np.ndarray) -> np.ndarray:
        """Blank-holder offset (mm): rim thickening plus the flange's tilt, less the holder's seating.

        The rim's thickening is partly elastic (it follows the present BHF) and partly plastic
        (`kept_mm`: each increment suppressed by the BHF it formed under, kept when the BHF rises)."""
        c = self.cfg.calibration
        present = self.rim_free_thickening(rim_radius) * self.rim_suppression(bhf_kN, rim_radius)
        rim = (1.0 - c.holder_lift_memory) * present + c.holder_lift_memory * kept_mm
        return rim * c.holder_lift_factor + tilt_mm - c.holder_seating_mm * bhf_kN / 100.0

    def grown_tilt(self, tilt_mm: np.ndarray, bhf_kN: np.ndarray, h0: float, h1: float) -> np.ndarray:
        """Flange tilt after the stroke h0 -> h1 under the BHF: formed early, flattened by a firm holder."""
        c = self.cfg.calibration
        if c.flange_tilt_mm == 0:
            return tilt_mm
        cap = c.flange_tilt_mm * np.exp(-bhf_kN / c.flange_tilt_bhf_kN)
        lam = c.flange_tilt_stroke_mm
        return np.minimum(tilt_mm + cap * (math.exp(-h0 / lam) - math.exp(-h1 / lam)), cap)

    def effective_depth(self, h: np.ndarray | float) -> np.ndarray:
        c = self.cfg.calibration
        return c.depth_factor * np.maximum(np.asarray(h, dtype=float) - c.stroke_offset_mm, 0.0)

    def beta(self, h: np.ndarray | float) -> np.ndarray:
        """Angle (rad) from the horizontal of the free span (inner common tangent of the two edge arcs)."""
        dy = self.effective_depth(h) - (self.a_p + self.a_d)  # height of die-edge centre over punch-edge centre
        D = np.sqrt(self.dx ** 2 + dy ** 2)
        alpha = np.arcsin(np.clip((self.a_p + self.a_d) / D, -1.0, 1.0))
        return np.clip(alpha + np.arctan2(dy, self.dx), 0.0, math.pi / 2)

    def span_length(self, h: np.ndarray | float) -> np.ndarray:
        """Length of the straight free span / wall between the two arcs."""
        dy = self.effective_depth(h) - (self.a_p + self.a_d)
        return np.sqrt(np.maximum(self.dx ** 2 + dy ** 2 - (self.a_p + self.a_d) ** 2, 0.0))

    def profile_area(self, h: np.ndarray | float) -> np.ndarray:
        """Mid-surface area of the cup profile inside the die-entry radius r_e at punch travel h (mm^2)."""
        b = self.beta(h)
        r_mid_span = 0.5 * (self.r_flat + self.a_p * np.sin(b) + self.r_e - self.a_d * np.sin(b))
        return (math.pi * self.r_flat ** 2
                + 2 * math.pi * self.a_p * (self.r_flat * b + self.a_p * (1 - np.cos(b)))
                + 2 * math.pi * self.a_d * (self.r_e * b - self.a_d * (1 - np.cos(b)))
                + 2 * math.pi * r_mid_span * self.span_length(h))

    def radius_at_area(self, h: float, n: int = 4096):
        """r(a) along the profile at stroke h as a fast lookup on a uniform grid of the cumulative area
        (profile_table's r(a), resampled; cached per h, the stage ends being few)."""
        cache = self._radius_lookups
        if h not in cache:
            a_prof, r_prof = self.profile_table(h)
            grid = np.interp(np.linspace(0.0, a_prof[-1], n), a_prof, r_prof)
            slope = np.append(np.diff(grid), 0.0)
            scale = (n - 1) / a_prof[-1]

            def lookup(area: np.ndarray) -> np.ndarray:
                x = area * scale
                np.clip(x, 0.0, n - 1.000001, out=x)
                i = x.astype(np.intp)
                x -= i
                x *= slope[i]
                x += grid[i]
                return x

            cache[h] = lookup
        return cache[h]

    def profile_table(self, h: float, n: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(cumulative area from the axis, radius) along the mid-surface profile up to r_e."""
        b = float(self.beta(h))
        seg_r = [np.linspace(0.0, self.r_flat, n)]
        phi = np.linspace(0.0, b, n)
        seg_r.append(self.r_flat + self.a_p * np.sin(phi))
        r1, r2 = self.r_flat + self.a_p * math.sin(b), self.r_e - self.a_d * math.sin(b)
        span = float(self.span_length(h))
        seg_r.append(np.linspace(r1, r2, n))
        seg_r.append(self.r_e - self.a_d * np.sin(phi[::-1]))
        lengths = [self.r_flat, self.a_p * b, span, self.a_d * b]
        r_all, a_all = [], []
        total = 0.0
        for r, L in zip(seg_r, lengths, strict=True):
            s = np.linspace(0.0, L, n)
            da = 2 * math.pi * 0.5 * (r[1:] + r[:-1]) * np.diff(s)
            a = total + np.concatenate([[0.0], np.cumsum(da)])
            total = a[-1]
            r_all.append(r)
            a_all.append(a)
        return np.concatenate(a_all), np.concatenate(r_all)


@dataclass
class _State:
    """Per-episode state arrays (n episodes)."""

    friction: np.ndarray  # (n,)
    rim_radius: np.ndarray  # R_o
    entry_origin: np.ndarray  # rho_e: original radius of the material at the die entry
    flange_thickness: np.ndarray  # mean flange thickness (volume bookkeeping)
    ring_volume: np.ndarray  # (n, M) material volume of each ring (mm^3)
    ring_weight: np.ndarray  # (n, M) w: ring area = w * E
    ring_E: np.ndarray  # (n, M) E = exp((sqrt3/2) eps), eps = current equivalent strain
    ring_g: np.ndarray  # (n, M) capacity level G(eps) reached (yield starts above it)
    ring_demand: np.ndarray  # (n, M) G demanded per N of wall tension (0 for empty rings)
    ring_beyond: np.ndarray  # (n, M) bool: strain beyond the capacity maximum (tears on yielding)
    failed: np.ndarray  # (n,) bool
    failed_before_stage: np.ndarray  # (n,) bool: failed before the stage now being integrated
    bhf_kN: np.ndarray  # (n,) BHF in force now
    tension_N: np.ndarray  # (n,) wall tension now
    peak_force_N: np.ndarray  # (n,)
    flange_tilt_mm: np.ndarray  # (n,) tilt lift of the flange (observation only)
    rim_kept_lift_mm: np.ndarray  # (n,) rim thickening kept from the BHF it formed under (observation only)
    flange_free_excess_mm: np.ndarray  # (n,) mean flange thickening without a holder, now
    flange_kept_excess_mm: np.ndarray  # (n,) mean flange thickening kept from the BHF it formed under
    last_observation: np.ndarray  # (n, 4) noise-free observation; frozen once an episode has failed

    def take(self, idx: np.ndarray | slice) -> _State:
        return _State(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})


def _initial_state(model: _Model, friction: np.ndarray) -> _State:
    n = friction.shape[0]
    M = model.n_rings
    st = _State(
        friction=friction.astype(float),
        rim_radius=np.full(n, model.R0),
        entry_origin=np.full(n, model.r_e),
        flange_thickness=np.full(n, model.s0),
        ring_volume=np.tile(model.initial_area * model.s0, (n, 1)),
        ring_weight=np.tile(model.initial_area, (n, 1)),
        ring_E=np.ones((n, M)),
        ring_g=np.full((n, M), model.g_lo),
        ring_demand=np.zeros((n, M)),
        ring_beyond=np.zeros((n, M), dtype=bool),
        failed=np.zeros(n, dtype=bool),
        failed_before_stage=np.zeros(n, dtype=bool),
        bhf_kN=np.full(n, model.cfg.schedule.prestage_bhf_kN),
        tension_N=np.zeros(n),
        peak_force_N=np.zeros(n),
        flange_tilt_mm=np.zeros(n),
        rim_kept_lift_mm=np.zeros(n),
        flange_free_excess_mm=np.zeros(n),
        flange_kept_excess_mm=np.zeros(n),
        last_observation=_pre_observation(model.cfg, n),
    )
    _update_demand(model, st)
    return st


def _update_demand(model: _Model, st: _State, column: int | None = None) -> None:
    """Recompute the G demand per N of tension: friction/contact transfer over base capacity."""
    cols = slice(None) if column is None else slice(column, column + 1)
    live = ~st.failed[:, None]
    transfer = st.friction[:, None] + model.cfg.calibration.punch_arc_load_transfer_per_rad
    vol = st.ring_volume[:, cols]
    factor = np.exp(-transfer * model.wrap_to_wall[None, cols]) * st.ring_weight[:, cols]
    capacity = model.capacity_base[None, cols] * np.where(vol > 0, vol, 1.0)
    st.ring_demand[:, cols] = np.where(live & (vol > 0), factor / capacity, 0.0)


def _thickening_suppression(model: _Model, bhf_kN: np.ndarray, friction: np.ndarray | float) -> np.ndarray:
    """Share of the flange's free thickening left under the holder: 1 / (1 + F_BH (1 + k mu) / F_ref)."""
    c = model.cfg.calibration
    return 1.0 / (1.0 + bhf_kN * (1.0 + c.thickening_friction_factor * friction) / c.thickening_suppression_kN)


def _free_thickening(model: _Model, origin: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Thickening (mm) of flange material from original radius `origin` now at `radius`, without a holder."""
    return model.s0 * model.cfg.calibration.flange_thickening_factor * (np.sqrt(origin / radius) - 1.0)


def _thickening(model: _Model, origin: np.ndarray, radius: np.ndarray, bhf_kN: np.ndarray,
                friction: np.ndarray | float) -> np.ndarray:
    """Flange thickness of material from original radius `origin` now at `radius`, under the BHF."""
    return model.s0 + _free_thickening(model, origin, radius) * _thickening_suppression(model, bhf_kN, friction)


def _ring_response(model: _Model, demand: np.ndarray, g: np.ndarray, E: np.ndarray,
                   tension: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(new E, yielding mask, demanded capacity level) per ring under wall tension (n,).

    Rings whose demanded level exceeds the level they reached stretch until capacity = load."""
    g_d = tension[:, None] * demand
    yielding = g_d > g
    E_new = E.copy()
    idx = np.flatnonzero(yielding)
    E_new.flat[idx] = model.E_lookup(g_d.flat[idx])
    return E_new, yielding, g_d


_CHUNK = 8192  # episodes per block: keeps the (n, M) temporaries in cache for large batches


def _advance_stage(model: _Model, st: _State, stage: int, bhf_target_kN: np.ndarray) -> None:
    """Integrate one control stage in place (in cache-sized blocks of episodes, which are independent)."""
    n = st.friction.size
    if n <= _CHUNK:
        _advance_block(model, st, stage, bhf_target_kN)
        return
    for start in range(0, n, _CHUNK):
        block = slice(start, min(start + _CHUNK, n))
        sub = st.take(block)
        _advance_block(model, sub, stage, bhf_target_kN[block])
        for f in dataclasses.fields(st):
            getattr(st, f.name)[block] = getattr(sub, f.name)


def _advance_block(model: _Model, st: _State, stage: int, bhf_target_kN: np.ndarray) -> None:
    """Integrate one control stage in place: BHF ramps from its current value to the target."""
    cfg = model.cfg
    hs = model.stage_h[stage]
    k = len(hs) - 1
    bhf_start = st.bhf_kN.copy()
    st.failed_before_stage = st.failed.copy()
    mu = st.friction
    r_e, s0, R0 = model.r_e, model.s0, model.R0
    c = cfg.calibration
    mu_contact = c.contact_friction_factor * mu
    for j in range(k):
        h0, h1 = hs[j], hs[j + 1]
        bhf = bhf_start + (bhf_target_kN - bhf_start) * (j + 0.5) / k
        alive = ~st.failed
        # --- drawing force from the flange at the current state
        rho_e, R_o = st.entry_origin, st.rim_radius
        s_e = _thickening(model, rho_e, np.full_like(rho_e, r_e), bhf, mu)
        eps_entry = np.log(rho_e / r_e)
        eps_rim = np.log(R0 / R_o)
        sigma_fm = 0.5 * (model.flow_stress(eps_entry) + model.flow_stress(eps_rim))
        ln_ratio = np.log(np.maximum(R_o, r_e) / r_e)
        # Siebel's terms on the initial sheet thickness (the classical form; the thickened flange
        # enters only the volume bookkeeping): docs/decisions/simulator.md, S9
        flange_force = 2 * math.pi * r_e * s0 * c.flange_resistance_factor * sigma_fm * ln_ratio \
            + 2 * mu_contact * bhf * 1e3
        bend_force = c.bending_factor * 2 * math.pi * model.r_w * s0 * model.flow_stress(eps_entry) \
            * s0 / (2 * cfg.geometry.die_edge_radius_mm) * model.bending_onset[stage][j]
        draw_tension = flange_force * np.exp(mu_contact * math.pi / 2) + bend_force
        # --- wall stretching at the full drawing tension vs the geometric surface growth
        d_area_geo = float(model.profile_area(h1) - model.profile_area(h0))
        w = st.ring_weight
        E_new, yielding, g_d = _ring_response(model, st.ring_demand, st.ring_g, st.ring_E, draw_tension)
        d_area_stretch = np.einsum("ij,ij->i", w, E_new - st.ring_E)
        tension = draw_tension.copy()
        limited = d_area_stretch > d_area_geo
        if limited.any():
            # the wall alone absorbs the increment: find the tension that stretches it just enough
            idx = np.nonzero(limited)[0]
            cols = np.flatnonzero(yielding[idx].any(axis=0))  # rings idle at full tension stay idle
            dem, g_s, E_s, w_s = (a[idx][:, cols] for a in (st.ring_demand, st.ring_g, st.ring_E, w))
            with np.errstate(divide="ignore"):
                lo = np.min(np.where(dem > 0, g_s / np.where(dem > 0, dem, 1.0), np.inf), axis=1)
            hi = draw_tension[idx].copy()
            f_lo, f_hi = -d_area_geo * np.ones(idx.size), d_area_stretch[idx] - d_area_geo
            for _ in range(_ROOT_ITERATIONS):  # regula falsi (Illinois) on the monotone stretch area
                t_mid = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
                g_try = t_mid[:, None] * dem
                f_mid = (w_s * np.maximum(model.E_lookup(g_try) - E_s, 0.0)).sum(axis=1) - d_area_geo
                up = f_mid > 0
                hi, f_hi = np.where(up, t_mid, hi), np.where(up, f_mid, f_hi)
                lo, f_lo = np.where(up, lo, t_mid), np.where(up, f_lo, f_mid)
                f_lo = np.where(up, 0.5 * f_lo, f_lo)
                f_hi = np.where(up, f_hi, 0.5 * f_hi)
            dem, g_s, E_s, w_s = (a[idx] for a in (st.ring_demand, st.ring_g, st.ring_E, w))
            t_lim = np.where(np.abs(f_lo) < np.abs(f_hi), lo, hi)
            E_l, y_l, g_l = _ring_response(model, dem, g_s, E_s, t_lim)
            E_new[idx], yielding[idx], g_d[idx], tension[idx] = E_l, y_l, g_l, t_lim
            d_area_stretch[idx] = np.einsum("ij,ij->i", w_s, E_l - E_s)
        # torn: demand above the capacity maximum, or a wall slot past it (drawn-in prestrain) yielding
        n_p = model.n_punch_rings
        torn = (g_d.max(axis=1) > model.G_max) | (yielding[:, n_p:] & st.ring_beyond[:, n_p:]).any(axis=1)
        drawn_area = np.maximum(d_area_geo - d_area_stretch, 0.0)
        # --- flange draw-in: volume conservation; new material enters the active wall slot
        d_volume = drawn_area * s_e
        rho_new = np.sqrt(rho_e ** 2 + d_volume / (math.pi * s0))
        rho_new = np.minimum(rho_new, R0 - 1e-6)
        slot = model.n_punch_rings + min(1 + int(0.5 * (h0 + h1) // model.wall_slot_width),
                                         cfg.numerics.wall_elements - 1)
        # failed episodes have zero ring demand (set below), so their rings no longer change
        st.ring_E = E_new
        st.ring_g = np.minimum(np.maximum(st.ring_g, g_d), model.G_max)
        # mix the drawn material into the slot: area-weighted strain, volumes add
        a_add = np.where(alive, drawn_area, 0.0)
        area_old = st.ring_weight[:, slot] * st.ring_E[:, slot]
        area_tot = area_old + a_add
        has = area_tot > 0
        eps_old = np.log(st.ring_E[:, slot]) / _SQRT3_2
        eps_mix = np.where(has, (area_old * eps_old + a_add * eps_entry) / np.where(has, area_tot, 1.0), 0.0)
        E_mix = np.exp(_SQRT3_2 * eps_mix)
        st.ring_volume[:, slot] += a_add * s_e
        st.ring_weight[:, slot] = area_tot / E_mix
        st.ring_E[:, slot] = E_mix
        g_mix = model.capacity_level(eps_mix)
        st.ring_beyond[:, slot] = eps_mix >= model.eps_instability
        st.ring_g[:, slot] = np.where(st.ring_beyond[:, slot], g_mix, np.maximum(g_mix, model.g_lo))
        _update_demand(model, st, slot)
        st.entry_origin = np.where(alive, rho_new, rho_e)
        # rim radius from the flange volume with the BHF-dependent mean thickness (fixed point)
        R_new = R_o
        volume = math.pi * (R0 ** 2 - st.entry_origin ** 2) * s0
        bhf_end = bhf_start + (bhf_target_kN - bhf_start) * (j + 1) / k
        memory = c.flange_thickening_memory
        origin_mid = 0.5 * (R0 + st.entry_origin)
        suppression = _thickening_suppression(model, bhf_end, mu)
        for _ in range(3):
            free_excess = _free_thickening(model, origin_mid, 0.5 * (R_new + r_e))
            kept_excess = st.flange_kept_excess_mm + (free_excess - st.flange_free_excess_mm) * suppression
            t_mean = s0 + (1.0 - memory) * free_excess * suppression + memory * kept_excess
            R_new = np.sqrt(r_e ** 2 + volume / (math.pi * t_mean))
        st.flange_free_excess_mm = np.where(alive, free_excess, st.flange_free_excess_mm)
        st.flange_kept_excess_mm = np.where(alive, kept_excess, st.flange_kept_excess_mm)
        if c.holder_lift_memory > 0:
            grown = model.rim_free_thickening(R_new) - model.rim_free_thickening(R_o)
            st.rim_kept_lift_mm = np.where(alive, st.rim_kept_lift_mm + grown * model.rim_suppression(bhf, R_new),
                                           st.rim_kept_lift_mm)
        st.rim_radius = np.where(alive, R_new, R_o)
        st.flange_tilt_mm = np.where(alive, model.grown_tilt(st.flange_tilt_mm, bhf, h0, h1), st.flange_tilt_mm)
        st.flange_thickness = np.where(alive, t_mean, st.flange_thickness)
        force = model.punch_force(tension, h1)
        st.tension_N = np.where(alive, tension, st.tension_N)
        st.peak_force_N = np.where(alive, np.maximum(st.peak_force_N, force), st.peak_force_N)
        # the load capacity of the wall: no part is intact past the tearing load (FailureConfig)
        newly_failed = (torn | (force > model.tearing_load)) & alive
        if newly_failed.any():
            st.failed = st.failed | newly_failed
            st.ring_demand[newly_failed] = 0.0
    st.bhf_kN = np.where(st.failed, st.bhf_kN, bhf_target_kN.astype(float))


def _observe(model: _Model, st: _State, stage: int) -> np.ndarray:
    """Noise-free observation rows (n, 4) after stage index ``stage`` (0-4), with the config's
    `observation_bias` (torn episodes keep their last)."""
    h = float(model.cfg.stroke_mm[stage])
    force = model.punch_force(st.tension_N, h)
    lift = model.holder_lift(st.rim_radius, st.bhf_kN.astype(float), st.flange_tilt_mm, st.rim_kept_lift_mm)
    obs = np.stack([force, _mean_infeed(model, st, h), lift, st.bhf_kN.astype(float)], axis=1)
    obs += model.observation_bias[stage]
    st.last_observation = np.where(st.failed_before_stage[:, None], st.last_observation, obs)
    return st.last_observation.copy()


_ROOT_ITERATIONS = 7
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(6)
_GAUSS_X, _GAUSS_W = 0.5 * (_GAUSS_X + 1.0), 0.5 * _GAUSS_W  # on [0, 1]


def _mean_infeed(model: _Model, st: _State, h: float) -> np.ndarray:
    """Mean radial inward displacement over the blank's nodes (uniform in original radius)."""
    R0, r_e, s0 = model.R0, model.r_e, model.s0
    rho_e = st.entry_origin
    # flange: material from rho now at r, r^2 = r_e^2 + (rho^2 - rho_e^2) s0 / t_mean (Gauss-Legendre)
    rho_f = rho_e[:, None] + (R0 - rho_e)[:, None] * _GAUSS_X[None, :]
    r_f = np.sqrt(r_e ** 2 + (rho_f ** 2 - rho_e[:, None] ** 2) * (s0 / st.flange_thickness)[:, None])
    flange = ((rho_f - r_f) @ _GAUSS_W) * (R0 - rho_e)
    # drawn material: the punch face does not stretch and each ring keeps its own stretch, so a material
    # point's place on the profile follows from cumulative areas, original (volume / s0) -> current;
    # the radial displacement is integrated over original radius with Gauss points in every ring
    radius_at_area = model.radius_at_area(h)
    face = math.pi * model.r_flat ** 2
    a_orig = face + np.cumsum(st.ring_volume / s0, axis=1)
    a_now = face + np.cumsum(st.ring_weight * st.ring_E, axis=1)
    a_now0 = np.concatenate([np.full_like(a_now[:, :1], face), a_now[:, :-1]], axis=1)
    rho1 = np.sqrt(a_orig / math.pi)
    rho0 = np.concatenate([np.full_like(rho1[:, :1], model.r_flat), rho1[:, :-1]], axis=1)
    width = rho1 - rho0
    # Gauss point g of a ring sits at rho0 + width g; its share of the ring's original area,
    # (rho^2 - rho0^2) / (rho1^2 - rho0^2) = (2 rho0 g + width g^2) / (rho0 + rho1), maps linearly
    # onto the ring's current area
    grown = (a_now - a_now0) / (rho0 + rho1)
    g = _RING_GAUSS_X
    r = radius_at_area(a_now0[..., None] + (2.0 * rho0 * grown)[..., None] * g + (width * grown)[..., None] * g ** 2)
    # integral of (rho - r) d rho over the rings (the punch face does not move)
    drawn = 0.5 * (rho1[:, -1] ** 2 - model.r_flat ** 2) - np.einsum("nmk,k,nm->n", r, _RING_GAUSS_W, width)
    return (flange + drawn) / R0


_RING_GAUSS_X, _RING_GAUSS_W = np.polynomial.legendre.leggauss(3)
_RING_GAUSS_X, _RING_GAUSS_W = 0.5 * (_RING_GAUSS_X + 1.0), 0.5 * _RING_GAUSS_W  # on [0, 1]


def _thinnest(st: _State) -> np.ndarray:
    area = st.ring_weight * st.ring_E
    t = st.ring_volume / np.where(area > 0, area, 1.0)
    return np.where(st.ring_volume > 0, t, np.inf).min(axis=1)


def _finish(model: _Model, st: _State) -> tuple[np.ndarray, np.ndarray]:
    """Draw-in and thinnest wall at the end of the stroke; a wall past the thinning limit fails the part."""
    thin = _thinnest(st)
    st.failed = st.failed | failed_parts(thin, st.peak_force_N, model.thickness_limit, model.tearing_load)
    return model.R0 - st.rim_radius, thin


def terminal_rewards(draw_in_mm: Any, min_thickness_mm: Any, failed: Any,
                     reward: RewardConfig | None = None) -> np.ndarray:
    """The terminal reward vectors (n, 2) = (material efficiency, thickness), each term in [0, scale].

    The one reward definition of the project: the fast model and the FE backend both score with it.
    Each term is the reference's linear map of its bound interval, clipped into [0, 1] and scaled;
    a failed (torn or unsolved) part, or a non-finite measure, scores the zero vector.
    """
    r = reward or RewardConfig()
    draw_in = np.atleast_1d(np.asarray(draw_in_mm, dtype=float))
    thickness = np.atleast_1d(np.asarray(min_thickness_mm, dtype=float))
    zero = np.atleast_1d(np.asarray(failed, dtype=bool)) | ~np.isfinite(draw_in) | ~np.isfinite(thickness)
    infeed = 1.0 - (draw_in - r.draw_in_best_mm) / (r.draw_in_worst_mm - r.draw_in_best_mm)
    thick = (thickness - r.thickness_worst_mm) / (r.thickness_best_mm - r.thickness_worst_mm)
    rewards = r.scale * np.clip(np.stack([infeed, thick], axis=1), 0.0, 1.0)
    rewards[np.broadcast_to(zero, draw_in.shape)] = 0.0
    return rewards


def _rewards(cfg: ProcessConfig, draw_in: np.ndarray, thickness: np.ndarray, failed: np.ndarray) -> np.ndarray:
    return terminal_rewards(draw_in, thickness, failed, cfg.reward)


def _pre_observation(cfg: ProcessConfig, n: int) -> np.ndarray:
    obs = np.zeros((n, len(OBSERVATION_FIELDS)))
    obs[:, 3] = cfg.schedule.prestage_bhf_kN
    return obs


def _check_actions(actions: Any, n: int) -> np.ndarray:
    a = np.asarray(actions)
    if a.shape != (n,):
        raise ValueError(f"actions must have shape ({n},), got {a.shape}")
    if a.dtype.kind not in "iu":
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise ValueError(f"actions must be integers 0..{N_ACTIONS - 1}, got {actions!r}")
    a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= N_ACTIONS):
        raise ValueError(f"action out of range 0..{N_ACTIONS - 1}: {a[(a < 0) | (a >= N_ACTIONS)][:5].tolist()}")
    return a


def _check_friction(friction: Any, n: int) -> np.ndarray:
    mu = np.asarray(friction, dtype=float)
    if mu.ndim == 0:
        mu = np.full(n, float(mu))
    if mu.shape != (n,):
        raise ValueError(f"friction must be a scalar or have shape ({n},), got {mu.shape}")
    if not np.all(np.isfinite(mu)) or np.any(mu < 0) or np.any(mu > 1):
        raise ValueError("friction coefficients must be finite and in [0, 1]")
    return mu


# ----------------------------------------------------------------------------------- public API
class DeepDrawingProcess:
    """The press for n episodes in lock-step (vectorized); separate RNG streams for friction and noise."""

    def __init__(self, config: ProcessConfig | None = None, seed: int | None = None) -> None:
        self.config = config or ProcessConfig()
        self._model = _Model(self.config)
        friction_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
        self._friction_rng = np.random.default_rng(friction_seed)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._state: _State | None = None
        self.stage = 0
        self.n = 0

    @property
    def friction(self) -> np.ndarray:
        """Friction coefficient of each running episode (simulator ground truth, never observed)."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state.friction.copy()

    def reset(self, n: int = 1, friction: Any = None) -> np.ndarray:
        """Start n episodes; returns the stage-0 observation (zeros, prestage BHF). Friction drawn unless given."""
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        n = int(n)
        mu = sample_friction(self.config, self._friction_rng, n) if friction is None else _check_friction(friction, n)
        self._state = _initial_state(self._model, mu)
        self.stage, self.n = 0, n
        return _pre_observation(self.config, n)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any]]:
        """Apply one BHF action per episode for the current stage.

        Returns (obs (n, 4) with noise, reward (n, 2), done, info); rewards are non-zero only at the
        end. info: noise_free_observation, friction, failed, and at the end rim_draw_in_mm,
        min_thickness_mm, peak_punch_force_N.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self.stage >= N_STAGES:
            raise RuntimeError(f"episode finished after {N_STAGES} stages; call reset()")
        a = _check_actions(actions, self.n)
        st = self._state
        _advance_stage(self._model, st, self.stage, self.config.bhf_levels_kN[a])
        self.stage += 1
        clean = _observe(self._model, st, self.stage - 1)
        noisy = clean + self._noise_rng.normal(size=clean.shape) * self.config.noise_sigma[None, :]
        done = self.stage == N_STAGES
        info: dict[str, Any] = {"noise_free_observation": clean, "friction": st.friction.copy(),
                                "failed": st.failed.copy()}
        reward = np.zeros((self.n, len(REWARD_FIELDS)))
        if done:
            draw_in, thin = _finish(self._model, st)
            info["failed"] = st.failed.copy()
            reward = _rewards(self.config, draw_in, thin, st.failed)
            info.update(rim_draw_in_mm=draw_in, min_thickness_mm=thin, peak_punch_force_N=st.peak_force_N.copy())
        return noisy, reward, done, info


def simulate_schedules(schedules: Any, friction: Any, config: ProcessConfig | None = None) -> dict[str, np.ndarray]:
    """Noise-free results of BHF schedules (n, 5) of action indices under friction (n,) (or a scalar)."""
    cfg = config or ProcessConfig()
    sched = np.asarray(schedules)
    if sched.ndim != 2 or sched.shape[1] != N_STAGES:
        raise ValueError(f"schedules must have shape (n, {N_STAGES}), got {sched.shape}")
    n = sched.shape[0]
    model = _Model(cfg)
    st = _initial_state(model, _check_friction(friction, n))
    obs = np.zeros((n, N_STAGES + 1, len(OBSERVATION_FIELDS)))
    obs[:, 0] = _pre_observation(cfg, n)
    for k in range(N_STAGES):
        a = _check_actions(sched[:, k], n)
        _advance_stage(model, st, k, cfg.bhf_levels_kN[a])
        obs[:, k + 1] = _observe(model, st, k)
    return _final_result(model, st, obs)


def _final_result(model: _Model, st: _State, obs: np.ndarray) -> dict[str, np.ndarray]:
    draw_in, thin = _finish(model, st)
    return {"observations": obs, "rewards": _rewards(model.cfg, draw_in, thin, st.failed), "failed": st.failed.copy(),
            "rim_draw_in_mm": draw_in, "min_thickness_mm": thin, "peak_punch_force_N": st.peak_force_N.copy(),
            "friction": st.friction.copy()}
