"""CalculiX finite element backend of the press: the reference process as an axisymmetric FE model.

Pure Python (numpy + subprocess); no ROS import. The pieces:

- `FemConfig`: geometry, material, mesh, contact and solver settings (defaults = the reference process
  of docs/process.md and the CalculiX settings of docs/fem.md).
- `build_input_deck(bhf_schedule_kN, friction, config)`: the CalculiX (Abaqus-style) input deck of one
  run: axisymmetric blank, rigid-by-constraint punch, die and blank holder, Ludwik flow curve, Coulomb
  friction, a seating step (BHF ramped to the pre-stage value) and one static step per control stage
  (punch displacement-controlled to the cumulative stroke, BHF ramped linearly to the stage value).
- `run_ccx(deck, workdir)`: runs `ccx` in a scratch directory, returns the solver's outcome.
- `parse_dat(text)`: reads the `.dat` print blocks (punch reaction force, blank-holder and blank node
  displacements) at the end of every step.
- `observables_from_states(...)`: observation rows, rim draw-in and minimum wall thickness.
- `punch_penetration(blocks, config)`: how deep the blank's top surface gets inside the punch over the
  printed increments, a check of the contact (`FemResult.max_punch_penetration_mm`).
- `FemSimulator`: simulates a BHF schedule (or a prefix of one) with an on-disk cache keyed by the BHF
  prefix, friction and every setting that changes the result; `FemEpisode` drives it stage by stage
  for the press node (`backend: fem`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from morl_interfaces.processes import with_parent_death_signal
from sim_node import process as reference_process

# The fast model's defaults are the reference process (config/process.yaml): the FE sections that
# describe the same process take their defaults from there, so the two backends cannot drift apart.
_REFERENCE = reference_process.ProcessConfig()

OBSERVATION_FIELDS = reference_process.OBSERVATION_FIELDS
REWARD_FIELDS = reference_process.REWARD_FIELDS
# CalculiX expands axisymmetric elements into a 2-degree wedge; printed reaction forces are the wedge's.
WEDGE_TO_FULL_CIRCLE = 180.0
# Hashed into every config fingerprint and raised whenever the deck gives other results for the same
# settings, so that cached results and datasets of another deck are never taken for this one's.
DECK_REVISION = 2


class FemError(RuntimeError):
    """The FE backend could not produce a result (ccx missing, crashed, or gave unreadable output)."""


class FemConfigError(ValueError):
    """An FE configuration value is missing, unknown or out of range; the message names the key."""


# ----------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class Geometry:
    """Reference geometry in mm (axis of symmetry = y, radius = x)."""

    blank_radius_mm: float = _REFERENCE.geometry.blank_radius_mm
    sheet_thickness_mm: float = _REFERENCE.geometry.sheet_thickness_mm
    punch_radius_mm: float = _REFERENCE.geometry.punch_radius_mm
    punch_edge_radius_mm: float = _REFERENCE.geometry.punch_edge_radius_mm
    die_opening_radius_mm: float = _REFERENCE.geometry.die_opening_radius_mm
    die_edge_radius_mm: float = _REFERENCE.geometry.die_edge_radius_mm
    # FE only (the fast model has no blank-holder profile).
    holder_inner_radius_mm: float = 22.5
    holder_round_mm: float = 6.0


@dataclass(frozen=True)
class Material:
    """Isotropic elastic-plastic steel; flow curve sigma_y = a + b * eps_p ** n (MPa)."""

    youngs_modulus_MPa: float = 210000.0
    poisson_ratio: float = 0.3
    ludwik_a_MPa: float = _REFERENCE.material.yield_stress_MPa
    ludwik_b_MPa: float = _REFERENCE.material.hardening_MPa
    ludwik_n: float = _REFERENCE.material.hardening_exponent
    max_plastic_strain: float = 1.0
    flow_curve_points: int = 21


@dataclass(frozen=True)
class Mesh:
    """Blank discretisation and tool facet sizes (mm)."""

    # Quadratic CAX8 40 x 3: CalculiX's linear CAX4 is a fully integrated C3D8 that locks and tears the
    # wall at 40-140 kN where the reference does not (docs/decisions/fem.md, F1).
    radial_elements: int = 40
    thickness_elements: int = 3
    tool_facet_straight_mm: float = 0.25
    tool_facet_round_mm: float = 0.125
    tool_layer_mm: float = 1.0
    blank_element_type: str = "CAX8"


@dataclass(frozen=True)
class Solver:
    """Contact, increment and process-control settings of the ccx run."""

    executable: str = "ccx"
    # Softer penalty and half the increment of the CAX4 settings: CAX8 then converges at 20 kN too,
    # where the flange tilts (F1); penetration at 400 MPa rim pressure stays below 0.01 mm.
    contact_stiffness_N_per_mm3: float = 5.0e4
    stick_slope_fraction: float = 0.1
    max_increment_mm: float = 0.06
    initial_increment_fraction: float = 0.01
    min_increment_fraction: float = 1.0e-7
    time_incrementation_controls: str = "8,10,9,30,10,4,0,10"
    timeout_s: float = 1800.0
    threads: int = 1
    nice: int = 19
    # Print the blank's and the punch's displacements every this many increments too (0: at step ends
    # only), for the penetration check at every increment; changes the output, not the result.
    print_increments: int = 0


@dataclass(frozen=True)
class Process:
    """Control schedule and reward definitions of the reference process."""

    bhf_levels_kN: tuple[float, ...] = _REFERENCE.schedule.bhf_levels_kN
    stroke_mm: tuple[float, ...] = _REFERENCE.schedule.stroke_mm
    pre_stage_bhf_kN: float = _REFERENCE.schedule.prestage_bhf_kN
    draw_in_bounds_mm: tuple[float, float] = (_REFERENCE.reward.draw_in_best_mm, _REFERENCE.reward.draw_in_worst_mm)
    thickness_bounds_mm: tuple[float, float] = (_REFERENCE.reward.thickness_worst_mm,
                                                _REFERENCE.reward.thickness_best_mm)
    reward_scale: float = _REFERENCE.reward.scale
    # No damage model: a wall thinner than this fraction of the sheet counts as a torn (failed) part
    # (the process config's failure.max_thinning, the one criterion of both backends).
    max_thinning: float = _REFERENCE.failure.max_thinning


@dataclass(frozen=True)
class FemConfig:
    """Every setting of the FE backend. `from_dict` accepts a nested mapping of overrides."""

    geometry: Geometry = field(default_factory=Geometry)
    material: Material = field(default_factory=Material)
    mesh: Mesh = field(default_factory=Mesh)
    solver: Solver = field(default_factory=Solver)
    process: Process = field(default_factory=Process)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> FemConfig:
        """Defaults overridden by `data` ({section: {key: value}}); unknown keys raise FemConfigError."""
        data = dict(data or {})
        sections = {f.name: f for f in dataclasses.fields(cls)}
        built = {}
        for name, value in data.items():
            if name not in sections:
                raise FemConfigError(f"unknown FE config section '{name}' (known: {sorted(sections)})")
            if not isinstance(value, Mapping):
                raise FemConfigError(f"FE config section '{name}' must be a mapping, got {type(value).__name__}")
            section_cls = sections[name].default_factory  # type: ignore[misc]
            known = {f.name: f for f in dataclasses.fields(section_cls)}
            kwargs = {}
            for key, item in value.items():
                if key not in known:
                    raise FemConfigError(f"unknown FE config key '{name}.{key}' (known: {sorted(known)})")
                default = getattr(section_cls(), key)
                kwargs[key] = _coerce(f"{name}.{key}", item, default)
            built[name] = section_cls(**kwargs)
        config = cls(**built)
        config.validate()
        return config

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> FemConfig:
        """Read a YAML file holding the sections at top level or under a `fem:` key."""
        import yaml

        with open(path, encoding="utf-8") as stream:
            data = yaml.safe_load(stream) or {}
        if not isinstance(data, Mapping):
            raise FemConfigError(f"{path}: FE config must be a mapping")
        return cls.from_dict(data.get("fem", data))

    @staticmethod
    def read_overrides(path: str | os.PathLike) -> dict[str, Any]:
        """The sections of an FE config YAML (at top level or under `fem:`), unvalidated, for `for_process`."""
        import yaml

        try:
            with open(path, encoding="utf-8") as stream:
                data = yaml.safe_load(stream) or {}
        except yaml.YAMLError as exc:
            raise FemConfigError(f"{path}: not valid YAML ({exc})") from exc
        except OSError as exc:
            raise FemConfigError(f"cannot read the FE config {path}: {exc.strerror}") from exc
        if not isinstance(data, Mapping) or not isinstance(data.get("fem", data), Mapping):
            raise FemConfigError(f"{path}: FE config must be a mapping")
        return dict(data.get("fem", data))

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), round-trips through `from_dict`."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def validate(self) -> None:
        """Raise FemConfigError naming the first value out of range."""
        g, m, s, p, mat = self.geometry, self.mesh, self.solver, self.process, self.material
        positive = {
            "geometry.blank_radius_mm": g.blank_radius_mm, "geometry.sheet_thickness_mm": g.sheet_thickness_mm,
            "geometry.punch_radius_mm": g.punch_radius_mm, "geometry.punch_edge_radius_mm": g.punch_edge_radius_mm,
            "geometry.die_edge_radius_mm": g.die_edge_radius_mm, "geometry.holder_round_mm": g.holder_round_mm,
            "material.youngs_modulus_MPa": mat.youngs_modulus_MPa,
            "mesh.tool_facet_straight_mm": m.tool_facet_straight_mm,
            "mesh.tool_facet_round_mm": m.tool_facet_round_mm, "mesh.tool_layer_mm": m.tool_layer_mm,
            "solver.contact_stiffness_N_per_mm3": s.contact_stiffness_N_per_mm3,
            "solver.max_increment_mm": s.max_increment_mm, "solver.timeout_s": s.timeout_s,
        }
        for key, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise FemConfigError(f"FE config '{key}' must be a positive finite number, got {value!r}")
        for key, value in {"mesh.radial_elements": m.radial_elements, "mesh.thickness_elements": m.thickness_elements,
                           "solver.threads": s.threads, "material.flow_curve_points": mat.flow_curve_points}.items():
            if value < 1:
                raise FemConfigError(f"FE config '{key}' must be >= 1, got {value}")
        if s.print_increments < 0:
            raise FemConfigError(f"FE config 'solver.print_increments' must be >= 0, got {s.print_increments}")
        if g.punch_edge_radius_mm >= g.punch_radius_mm:
            raise FemConfigError("FE config 'geometry.punch_edge_radius_mm' must be below the punch radius")
        if not g.punch_radius_mm + g.sheet_thickness_mm * 0.5 < g.die_opening_radius_mm < g.blank_radius_mm:
            raise FemConfigError("FE config 'geometry.die_opening_radius_mm' must lie between punch and blank radius")
        if list(p.stroke_mm) != sorted(p.stroke_mm) or p.stroke_mm[0] <= 0:
            raise FemConfigError(f"FE config 'process.stroke_mm' must be increasing and positive, got {p.stroke_mm}")
        if m.blank_element_type not in ("CAX4", "CAX4R", "CAX8"):
            raise FemConfigError("FE config 'mesh.blank_element_type' must be CAX4, CAX4R or CAX8, "
                                 f"got {m.blank_element_type!r}")
        if not 0 < p.max_thinning < 1:
            raise FemConfigError(f"FE config 'process.max_thinning' must be in (0, 1), got {p.max_thinning}")

    @property
    def n_stages(self) -> int:
        return len(self.process.stroke_mm)

    def reward_config(self) -> reference_process.RewardConfig:
        """The reward bounds as the fast model's RewardConfig (one reward function serves both)."""
        (best, worst), (thin, thick) = self.process.draw_in_bounds_mm, self.process.thickness_bounds_mm
        return reference_process.RewardConfig(draw_in_best_mm=best, draw_in_worst_mm=worst, thickness_worst_mm=thin,
                                              thickness_best_mm=thick, scale=self.process.reward_scale)

    @classmethod
    def for_process(cls, process_config: reference_process.ProcessConfig,
                    overrides: Mapping[str, Any] | None = None) -> FemConfig:
        """The FE config of the process a fast-model config describes, plus FE-only `overrides`
        (mesh, solver, blank-holder profile); overriding a shared value is refused."""
        shared = _shared_sections(process_config)
        data = {name: dict(section) for name, section in (overrides or {}).items()}
        for section, values in shared.items():
            for key, value in values.items():
                given = data.get(section, {}).get(key)
                if given is not None and _plain_list(given) != _plain_list(value):
                    raise FemConfigError(f"FE config '{section}.{key}' = {given!r} contradicts the process config "
                                         f"({value!r}); set it there, where both backends read it")
            data[section] = {**data.get(section, {}), **values}
        return cls.from_dict(data)

    def require_process(self, process_config: reference_process.ProcessConfig, what: str = "the FE config") -> None:
        """Raise FemConfigError listing the mismatches when this FE config is of another process."""
        mismatches = self.reference_mismatches(process_config)
        if mismatches:
            raise FemConfigError(f"{what} describes another process than the fast model's config: "
                                 + "; ".join(mismatches))

    def reference_mismatches(self, process_config: reference_process.ProcessConfig) -> list[str]:
        """The shared settings (geometry, material, schedule, reward bounds) where this FE config and a
        fast-model config describe different processes, as 'section.key: fe vs process' lines."""
        mine = self.to_dict()
        return [f"{section}.{key}: {mine[section][key]!r} (FE) vs {value!r} (process)"
                for section, values in _shared_sections(process_config).items() for key, value in values.items()
                if _plain_list(mine[section][key]) != _plain_list(value)]

    @property
    def thickness_limit_mm(self) -> float:
        """A wall thinner than this is torn (`process.max_thinning` of the sheet)."""
        return (1.0 - self.process.max_thinning) * self.geometry.sheet_thickness_mm

    @property
    def tearing_load_N(self) -> float:
        """The cup wall's load capacity by the fast model's formula (`sim_node.process.tearing_load_N`)."""
        g, m = self.geometry, self.material
        return reference_process.tearing_load_N(g.punch_radius_mm, g.sheet_thickness_mm, m.ludwik_a_MPa,
                                                m.ludwik_b_MPa, m.ludwik_n)

    def fingerprint(self) -> str:
        """Hash of every setting that changes a result and of the deck's revision (not the executable
        path, timeout, niceness, threads or output frequency)."""
        data = self.to_dict()
        for key in ("executable", "timeout_s", "nice", "threads", "print_increments"):
            data["solver"].pop(key)
        data["deck_revision"] = DECK_REVISION
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _plain_list(value: Any) -> Any:
    return [float(v) for v in value] if isinstance(value, (list, tuple)) else value


def _shared_sections(pc: reference_process.ProcessConfig) -> dict[str, dict[str, Any]]:
    """The FE config values that a fast-model ProcessConfig fixes (same process, other names)."""
    g, m, sch, r = pc.geometry, pc.material, pc.schedule, pc.reward
    return {
        "geometry": {name: getattr(g, name) for name in ("blank_radius_mm", "sheet_thickness_mm", "punch_radius_mm",
                                                         "punch_edge_radius_mm", "die_opening_radius_mm",
                                                         "die_edge_radius_mm")},
        "material": {"ludwik_a_MPa": m.yield_stress_MPa, "ludwik_b_MPa": m.hardening_MPa,
                     "ludwik_n": m.hardening_exponent},
        "process": {"bhf_levels_kN": list(sch.bhf_levels_kN), "stroke_mm": list(sch.stroke_mm),
                    "pre_stage_bhf_kN": sch.prestage_bhf_kN,
                    "draw_in_bounds_mm": [r.draw_in_best_mm, r.draw_in_worst_mm],
                    "thickness_bounds_mm": [r.thickness_worst_mm, r.thickness_best_mm], "reward_scale": r.scale,
                    "max_thinning": pc.failure.max_thinning},
    }


def _coerce(key: str, value: Any, default: Any) -> Any:
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise FemConfigError(f"FE config '{key}' must be a list, got {value!r}")
        try:
            items = tuple(float(v) for v in value)
        except (TypeError, ValueError) as exc:
            raise FemConfigError(f"FE config '{key}' must hold numbers, got {value!r}") from exc
        if not all(math.isfinite(v) for v in items):
            raise FemConfigError(f"FE config '{key}' holds a non-finite number: {value!r}")
        return items
    if isinstance(default, bool) or isinstance(default, str):
        if not isinstance(value, type(default)):
            raise FemConfigError(f"FE config '{key}' must be a {type(default).__name__}, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise FemConfigError(f"FE config '{key}' must be an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FemConfigError(f"FE config '{key}' must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise FemConfigError(f"FE config '{key}' must be finite, got {value!r}")
    return float(value)


# ------------------------------------------------------------------------------------------ mesh
@dataclass
class Model:
    """Node coordinates, element connectivity and the named sets of one FE model."""

    nodes: dict[int, tuple[float, float]] = field(default_factory=dict)
    elements: dict[str, list[tuple[int, tuple[int, int, int, int]]]] = field(default_factory=dict)
    node_sets: dict[str, list[int]] = field(default_factory=dict)
    surfaces: dict[str, list[tuple[int, str]]] = field(default_factory=dict)
    blank_grid: np.ndarray | None = None  # node ids (radial index i, thickness index j)
    holder_reference_node: int = 0


def _blank_node_id(i: int, j: int, n_thickness: int) -> int:
    return 1 + i * (n_thickness + 1) + j


def _polyline(points: list[tuple[float, float]], step: float) -> list[tuple[float, float]]:
    """Straight segments between `points`, each split into facets no longer than `step` (end excluded)."""
    out = []
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:], strict=True):
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / step - 1e-9))
        out.extend((x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n) for k in range(n))
    return out


def _arc(center: tuple[float, float], radius: float, start_deg: float, end_deg: float,
         step: float) -> list[tuple[float, float]]:
    """Arc points from start to end angle, facets no longer than `step` (end excluded)."""
    sweep = math.radians(end_deg - start_deg)
    n = max(2, math.ceil(abs(sweep) * radius / step - 1e-9))
    a0 = math.radians(start_deg)
    return [(center[0] + radius * math.cos(a0 + sweep * k / n), center[1] + radius * math.sin(a0 + sweep * k / n))
            for k in range(n)]


def tool_profiles(config: FemConfig) -> dict[str, list[tuple[float, float]]]:
    """Contact profiles of punch, die and blank holder, each traversed with the tool body on its left."""
    g, m = config.geometry, config.mesh
    t = g.sheet_thickness_mm
    straight, rnd = m.tool_facet_straight_mm, m.tool_facet_round_mm
    stroke = config.process.stroke_mm[-1]
    outer = g.blank_radius_mm + 5.0
    wall = stroke + 10.0
    rp, re_p = g.punch_radius_mm, g.punch_edge_radius_mm
    punch = (_polyline([(0.0, t), (rp - re_p, t)], straight)
             + _arc((rp - re_p, t + re_p), re_p, -90.0, 0.0, rnd)
             + _polyline([(rp, t + re_p), (rp, t + re_p + wall)], straight) + [(rp, t + re_p + wall)])
    rd, re_d = g.die_opening_radius_mm, g.die_edge_radius_mm
    die = (_polyline([(outer, 0.0), (rd + re_d, 0.0)], straight)
           + _arc((rd + re_d, -re_d), re_d, 90.0, 180.0, rnd)
           + _polyline([(rd, -re_d), (rd, -re_d - wall)], straight) + [(rd, -re_d - wall)])
    rh, re_h = g.holder_inner_radius_mm, g.holder_round_mm
    top = t + re_h + 4.0
    holder = (_polyline([(rh, top), (rh, t + re_h)], straight)
              + _arc((rh + re_h, t + re_h), re_h, 180.0, 270.0, rnd)
              + _polyline([(rh + re_h, t), (outer, t)], straight) + [(outer, t)])
    return {"PUNCH": punch, "DIE": die, "HOLDER": holder}


def build_model(config: FemConfig) -> Model:
    """Nodes, elements, sets and contact surfaces of blank and tools."""
    g, m = config.geometry, config.mesh
    nr, nt = m.radial_elements, m.thickness_elements
    quadratic = m.blank_element_type == "CAX8"
    step = 2 if quadratic else 1  # quadratic elements: grid of corner and mid-side positions
    model = Model()
    grid = np.zeros((step * nr + 1, step * nt + 1), dtype=int)
    for i in range(step * nr + 1):
        for j in range(step * nt + 1):
            if quadratic and i % 2 and j % 2:
                continue  # element centres carry no node in CAX8
            nid = _blank_node_id(i, j, step * nt)
            grid[i, j] = nid
            model.nodes[nid] = (g.blank_radius_mm * i / (step * nr), g.sheet_thickness_mm * j / (step * nt))
    model.blank_grid = grid
    blank_elements = []
    eid = 0
    for i in range(0, step * nr, step):
        for j in range(0, step * nt, step):
            eid += 1
            corners = (grid[i, j], grid[i + step, j], grid[i + step, j + step], grid[i, j + step])
            if quadratic:
                corners += (grid[i + 1, j], grid[i + 2, j + 1], grid[i + 1, j + 2], grid[i, j + 1])
            blank_elements.append((eid, tuple(int(c) for c in corners)))
    model.elements["BLANK"] = blank_elements
    model.node_sets["BLANK"] = [int(n) for n in grid.ravel() if n]
    model.node_sets["AXIS"] = [int(n) for n in grid[0, :]]
    model.node_sets["RIM"] = [int(n) for n in grid[-1, :]]
    # Surfaces in material coordinates: bottom faces (S1) touch the die, top faces (S3) punch or holder.
    # The punch sees every top face: the wall drawn in from the flange lies against the punch's side.
    # The holder sees those outside the punch, which is all of the blank its inner radius can reach.
    split_radius = 0.5 * (g.punch_radius_mm + g.die_opening_radius_mm)
    bottom, top, top_holder = [], [], []
    for (e, _conn), (i, j) in zip(blank_elements, ((i, j) for i in range(nr) for j in range(nt)), strict=False):
        x_mid = g.blank_radius_mm * (i + 0.5) / nr
        if j == 0:
            bottom.append((e, "S1"))
        if j == nt - 1:
            top.append((e, "S3"))
            if x_mid >= split_radius:
                top_holder.append((e, "S3"))
    model.surfaces.update({"BLANK_BOTTOM": bottom, "BLANK_TOP": top, "BLANK_TOP_HOLDER": top_holder})

    next_node = int(grid.max()) + 1
    for name, profile in tool_profiles(config).items():
        pts = np.asarray(profile)
        tangents = np.gradient(pts, axis=0)
        tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
        left = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
        offset = pts + m.tool_layer_mm * left
        front_ids = list(range(next_node, next_node + len(pts)))
        back_ids = list(range(next_node + len(pts), next_node + 2 * len(pts)))
        next_node += 2 * len(pts)
        for nid, xy in zip(front_ids, pts, strict=True):
            model.nodes[nid] = (float(xy[0]), float(xy[1]))
        for nid, xy in zip(back_ids, offset, strict=True):
            model.nodes[nid] = (float(xy[0]), float(xy[1]))
        elements, faces = [], []
        for k in range(len(pts) - 1):
            eid += 1
            # Counter-clockwise with the profile edge as face S1, whose outward normal faces the blank.
            elements.append((eid, (front_ids[k], front_ids[k + 1], back_ids[k + 1], back_ids[k])))
            on_axis = min(pts[k, 0], pts[k + 1, 0]) < 1e-9
            if not on_axis:
                faces.append((eid, "S1"))
        model.elements[name] = elements
        model.surfaces[name + "_SURFACE"] = faces
        model.node_sets[name] = front_ids + back_ids
    model.holder_reference_node = model.node_sets["HOLDER"][-1]
    return model


def flow_curve(material: Material) -> list[tuple[float, float]]:
    """(yield stress MPa, plastic strain) pairs of the Ludwik curve, denser at small strains."""
    strains = material.max_plastic_strain * np.linspace(0.0, 1.0, material.flow_curve_points) ** 2
    stress = material.ludwik_a_MPa + material.ludwik_b_MPa * strains ** material.ludwik_n
    return [(float(s), float(e)) for s, e in zip(stress, strains, strict=True)]


# ------------------------------------------------------------------------------------------- deck
def validate_schedule(bhf_schedule_kN: Sequence[float], friction: float, config: FemConfig) -> list[float]:
    """Check a BHF prefix (kN, 1..n_stages values) and friction; return the schedule as floats."""
    schedule = [float(v) for v in bhf_schedule_kN]
    if not 1 <= len(schedule) <= config.n_stages:
        raise ValueError(f"BHF schedule must have 1..{config.n_stages} stages, got {len(schedule)}")
    for k, v in enumerate(schedule):
        if not math.isfinite(v) or v <= 0 or v > 10 * max(config.process.bhf_levels_kN):
            raise ValueError(f"BHF of stage {k} must be a positive finite force in kN, got {bhf_schedule_kN[k]!r}")
    if not (isinstance(friction, (int, float)) and math.isfinite(friction) and 0 <= friction < 1):
        raise ValueError(f"friction must be a finite coefficient in [0, 1), got {friction!r}")
    return schedule


def actions_to_bhf(actions: Sequence[int], config: FemConfig) -> list[float]:
    """Action indices 0..6 -> BHF levels in kN (bad indices raise ValueError naming the stage)."""
    levels = config.process.bhf_levels_kN
    out = []
    for k, a in enumerate(actions):
        if isinstance(a, bool) or not isinstance(a, (int, np.integer)) or not 0 <= int(a) < len(levels):
            raise ValueError(f"action of stage {k} must be an integer in 0..{len(levels) - 1}, got {a!r}")
        out.append(levels[int(a)])
    return out


def _format_ids(ids: Sequence[int], per_line: int = 16) -> str:
    return "\n".join(", ".join(str(i) for i in ids[k:k + per_line]) for k in range(0, len(ids), per_line))


# (slave, master) surfaces of the deck's contact pairs.
CONTACT_PAIRS = (("BLANK_BOTTOM", "DIE_SURFACE"), ("BLANK_TOP", "PUNCH_SURFACE"),
                 ("BLANK_TOP_HOLDER", "HOLDER_SURFACE"))


def build_input_deck(bhf_schedule_kN: Sequence[float], friction: float, config: FemConfig | None = None,
                     title: str = "morl_control deep drawing") -> str:
    """CalculiX input deck: seating step plus one static NLGEOM step per stage of `bhf_schedule_kN`."""
    config = config or FemConfig()
    schedule = validate_schedule(bhf_schedule_kN, friction, config)
    model = build_model(config)
    s, p, mat = config.solver, config.process, config.material
    lines = ["*HEADING", title, "*NODE"]
    lines += [f"{nid}, {x:.9g}, {y:.9g}" for nid, (x, y) in sorted(model.nodes.items())]
    for name, elements in model.elements.items():
        element_type = config.mesh.blank_element_type if name == "BLANK" else "CAX4"
        lines.append(f"*ELEMENT, TYPE={element_type}, ELSET={name}")
        lines += [f"{e}, " + ", ".join(str(n) for n in conn) for e, conn in elements]
    for name, ids in model.node_sets.items():
        lines += [f"*NSET, NSET={name}", _format_ids(ids)]
    lines += ["*NSET, NSET=HOLDER_REF", str(model.holder_reference_node),
              "*NSET, NSET=PUNCH_REF", str(model.node_sets["PUNCH"][0])]
    for name, faces in model.surfaces.items():
        lines.append(f"*SURFACE, NAME={name}, TYPE=ELEMENT")
        lines += [f"{e}, {face}" for e, face in faces]
    lines += ["*MATERIAL, NAME=STEEL", "*ELASTIC", f"{mat.youngs_modulus_MPa:.9g}, {mat.poisson_ratio:.9g}",
              "*PLASTIC"]
    lines += [f"{stress:.9g}, {strain:.9g}" for stress, strain in flow_curve(mat)]
    lines += ["*MATERIAL, NAME=TOOL", "*ELASTIC", f"{mat.youngs_modulus_MPa:.9g}, {mat.poisson_ratio:.9g}"]
    lines += ["*SOLID SECTION, ELSET=BLANK, MATERIAL=STEEL"]
    for name in ("PUNCH", "DIE", "HOLDER"):
        lines += [f"*SOLID SECTION, ELSET={name}, MATERIAL=TOOL"]
    # Blank holder moves as one body: every node's vertical dof equals the reference node's.
    lines.append("*EQUATION")
    for nid in model.node_sets["HOLDER"]:
        if nid != model.holder_reference_node:
            lines += ["2", f"{nid}, 2, 1., {model.holder_reference_node}, 2, -1."]
    k = s.contact_stiffness_N_per_mm3
    lines += ["*SURFACE INTERACTION, NAME=TOOL_CONTACT", "*SURFACE BEHAVIOR, PRESSURE-OVERCLOSURE=LINEAR",
              f"{k:.9g}", "*FRICTION", f"{friction:.9g}, {k * s.stick_slope_fraction:.9g}"]
    for slave, master in CONTACT_PAIRS:
        lines += ["*CONTACT PAIR, INTERACTION=TOOL_CONTACT, TYPE=SURFACE TO SURFACE", f"{slave}, {master}"]
    lines += ["*BOUNDARY", "AXIS, 1, 1", "DIE, 1, 2", "PUNCH, 1, 1", "HOLDER, 1, 1"]

    frequency = s.print_increments or 100000
    stage_ends = [0.0] + list(p.stroke_mm[:len(schedule)])
    forces = [p.pre_stage_bhf_kN] + schedule
    for step_index in range(len(schedule) + 1):
        stroke_len = stage_ends[step_index] - stage_ends[step_index - 1] if step_index else p.stroke_mm[0]
        max_inc = min(1.0, s.max_increment_mm / stroke_len)
        init_inc = min(max_inc, s.initial_increment_fraction)
        lines += [f"** step {step_index}: " + ("seating" if step_index == 0 else f"control stage {step_index - 1}"),
                  "*STEP, NLGEOM, INC=100000", "*STATIC",
                  f"{init_inc:.6g}, 1.0, {s.min_increment_fraction:.6g}, {max_inc:.6g}",
                  "*CONTROLS, PARAMETERS=TIME INCREMENTATION", s.time_incrementation_controls,
                  # Loads ramp linearly over a static step from the previous step's value (default ramp).
                  "*BOUNDARY", f"PUNCH, 2, 2, {-stage_ends[step_index]:.9g}",
                  "*CLOAD", f"HOLDER_REF, 2, {-forces[step_index] * 1000.0:.9g}",
                  # The frequency holds for every print of the step; the step's end is always printed.
                  f"*NODE PRINT, NSET=PUNCH, TOTALS=ONLY, FREQUENCY={frequency}", "RF",
                  # Die reaction = punch force + holder contact force: checks the BHF that really acts.
                  f"*NODE PRINT, NSET=DIE, TOTALS=ONLY, FREQUENCY={frequency}", "RF",
                  f"*NODE PRINT, NSET=HOLDER_REF, FREQUENCY={frequency}", "U",
                  # The punch's position: what the penetration check measures the blank against.
                  f"*NODE PRINT, NSET=PUNCH_REF, FREQUENCY={frequency}", "U",
                  f"*NODE PRINT, NSET=BLANK, FREQUENCY={frequency}", "U",
                  "*END STEP"]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ solve
@dataclass
class SolverOutcome:
    """What one ccx run gave: success flag, the solver's message on failure, the .dat text, timing."""

    ok: bool
    message: str
    dat_text: str
    wall_s: float
    increments: int
    # Stopped from outside (wall-clock limit, SIGTERM/SIGKILL/SIGINT/SIGHUP): a fact about the machine's
    # load and its operator, not about the model. A crash of ccx itself (SIGSEGV, SIGABRT) is not transient.
    transient: bool = False
    # ccx itself died (a signal of its own, e.g. SIGABRT on "stack smashing detected"), rather than
    # giving up on the model (*ERROR, too many cutbacks): a defect of the solver that another increment
    # sequence may avoid.
    crashed: bool = False


_EXTERNAL_STOP_SIGNALS = {signal.SIGTERM, signal.SIGKILL, signal.SIGINT, signal.SIGHUP}


def ccx_executable(config: FemConfig | None = None) -> str | None:
    """Absolute path of the configured ccx program, or None when it is not installed."""
    config = config or FemConfig()
    return shutil.which(config.solver.executable)


def ccx_version(config: FemConfig | None = None) -> str:
    """Version string ccx reports (`ccx -v`), e.g. 'Version 2.20'; FemError when ccx is missing."""
    exe = ccx_executable(config)
    if exe is None:
        raise FemError(f"CalculiX '{(config or FemConfig()).solver.executable}' not found on PATH "
                       "(install the Debian package calculix-ccx)")
    # Outside the caller's directory: whatever the program writes must not land in the work tree.
    out = subprocess.run([exe, "-v"], capture_output=True, text=True, timeout=60, cwd=tempfile.gettempdir())
    match = re.search(r"Version\s+([0-9][0-9.]*)", out.stdout + out.stderr)
    return f"CalculiX {match.group(1)}" if match else (out.stdout + out.stderr).strip()[:80]


_FAILURE_PATTERNS = (r"\*ERROR[^\n]*(?:\n[^\n*]+){0,3}", r"too many cutbacks[^\n]*", r"increment size smaller[^\n]*")


def solver_failure_message(log_text: str) -> str:
    """The solver's own words for why it stopped (first *ERROR block), or a generic note."""
    for pattern in _FAILURE_PATTERNS:
        match = re.search(pattern, log_text, flags=re.IGNORECASE)
        if match:
            return " ".join(match.group(0).split())
    tail = " ".join(log_text.strip().splitlines()[-3:])
    return f"ccx stopped without 'Job finished' (last output: {tail[:200]})"


# A solve that crashes ccx is run once more with the maximum increment scaled by this.
CRASH_RETRY_INCREMENT_FACTOR = 0.8


def crash_retry_config(config: FemConfig) -> FemConfig:
    """The config of the one retry after a ccx crash: the same deck with a finer maximum increment."""
    solver = dataclasses.replace(config.solver,
                                 max_increment_mm=config.solver.max_increment_mm * CRASH_RETRY_INCREMENT_FACTOR)
    return dataclasses.replace(config, solver=solver)


def run_ccx(deck: str, workdir: str | os.PathLike | None = None, config: FemConfig | None = None,
            keep: bool = False) -> SolverOutcome:
    """Run ccx on `deck` in a fresh scratch directory (under `workdir` if given); one thread, niced.

    A run that does not finish ('Job finished' missing, nonzero exit, timeout) returns ok=False with the
    solver's message; the scratch directory is removed unless `keep`.
    """
    config = config or FemConfig()
    exe = ccx_executable(config)
    if exe is None:
        raise FemError(f"CalculiX '{config.solver.executable}' not found on PATH (install calculix-ccx)")
    scratch = Path(tempfile.mkdtemp(prefix="ccx_", dir=workdir))
    try:
        (scratch / "job.inp").write_text(deck, encoding="utf-8")
        env = dict(os.environ, OMP_NUM_THREADS=str(config.solver.threads),
                   CCX_NPROC_EQUATION_SOLVER=str(config.solver.threads))
        # Killed with the process that waits for it: a killed campaign leaves no solver running.
        command = with_parent_death_signal([exe, "job"])
        if config.solver.nice > 0 and shutil.which("nice"):
            command = ["nice", "-n", str(config.solver.nice)] + command
        start = time.monotonic()
        try:
            proc = subprocess.run(command, cwd=scratch, env=env, capture_output=True, text=True,
                                  timeout=config.solver.timeout_s)
            log_text, code = proc.stdout + proc.stderr, proc.returncode
        except subprocess.TimeoutExpired as exc:
            log_text = (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
            return SolverOutcome(False, f"ccx timed out after {config.solver.timeout_s:.0f} s", "",
                                 time.monotonic() - start, log_text.count(" attempt 1"), transient=True)
        wall = time.monotonic() - start
        dat_path = scratch / "job.dat"
        dat_text = dat_path.read_text(encoding="utf-8", errors="replace") if dat_path.exists() else ""
        increments = len(re.findall(r"increment\s+\d+\s+attempt\s+1\b", log_text))
        finished = "Job finished" in log_text and code == 0
        message = "" if finished else solver_failure_message(log_text)
        stopped = code < 0 and -code in _EXTERNAL_STOP_SIGNALS
        if stopped:
            message = f"ccx was stopped by {signal.Signals(-code).name} from outside"
        # died of its own signal: negative code, or a shell's 128 + signal
        crashed = not finished and not stopped and (code < 0 or 128 < code < 160)
        return SolverOutcome(finished, message, dat_text, wall, increments, transient=stopped, crashed=crashed)
    finally:
        if not keep:
            shutil.rmtree(scratch, ignore_errors=True)


# ----------------------------------------------------------------------------------------- parse
_BLOCK_HEADER = re.compile(
    r"^\s*(?P<kind>total force|forces|displacements)\s+\((?P<comps>[a-z,]+)\)\s+for set\s+(?P<set>\S+)"
    r"\s+and time\s+(?P<time>[-+0-9.Ee]+)\s*$")


@dataclass
class DatBlock:
    """One print block of a .dat file: quantity, node set, total time and rows (node id -> values)."""

    kind: str
    node_set: str
    time: float
    values: dict[int, np.ndarray]
    total: np.ndarray | None = None


def parse_dat(text: str) -> list[DatBlock]:
    """Every print block of a CalculiX .dat text, in file order.

    Raises FemError naming the line when a block's numbers cannot be read (corrupt or truncated file).
    """
    blocks: list[DatBlock] = []
    current: DatBlock | None = None
    for line_no, line in enumerate(text.splitlines(), start=1):
        header = _BLOCK_HEADER.match(line)
        if header:
            current = DatBlock(header["kind"], header["set"].upper(), float(header["time"]), {})
            blocks.append(current)
            continue
        stripped = line.strip()
        if not stripped or current is None:
            continue
        try:
            numbers = [float(v) for v in stripped.split()]
        except ValueError as exc:
            raise FemError(f".dat line {line_no}: unreadable numbers in block '{current.kind}' of set "
                           f"{current.node_set}: {stripped[:60]!r}") from exc
        if current.kind == "total force":
            if len(numbers) != 3 or current.total is not None:
                raise FemError(f".dat line {line_no}: expected one row of 3 totals for set {current.node_set}")
            current.total = np.asarray(numbers)
        else:
            if len(numbers) != 4 or not numbers[0].is_integer():
                raise FemError(f".dat line {line_no}: expected 'node ux uy uz' in set {current.node_set}, "
                               f"got {stripped[:60]!r}")
            current.values[int(numbers[0])] = np.asarray(numbers[1:])
    return blocks


@dataclass
class StageState:
    """Raw FE state at the end of one step: punch force (full circle, N), holder and blank displacements.

    `die_force_N` is the die's full-circle reaction (NaN in output written before it was printed).
    """

    time: float
    punch_force_N: float
    holder_uy_mm: float
    blank_displacement: dict[int, np.ndarray]
    die_force_N: float = math.nan

    @property
    def holder_contact_force_N(self) -> float:
        """Force the blank holder presses on the blank: the blank's vertical equilibrium, die - punch."""
        return self.die_force_N - self.punch_force_N


def stage_states(blocks: Sequence[DatBlock], n_steps: int) -> list[StageState]:
    """Group the blocks per step end (total time 1, 2, ...); FemError when a step's output is missing."""
    by_time: dict[float, dict[str, DatBlock]] = {}
    for block in blocks:
        if block.kind == "total force":
            key = "RF" if block.node_set == "PUNCH" else "RF_" + block.node_set
        else:
            key = block.node_set
        by_time.setdefault(round(block.time, 6), {})[key] = block
    states = []
    for step in range(1, n_steps + 1):
        group = by_time.get(float(step))
        if group is None or not {"RF", "HOLDER_REF", "BLANK"} <= set(group):
            raise FemError(f".dat output of step {step} (total time {step}) is missing or incomplete")
        if group["RF"].total is None or len(group["HOLDER_REF"].values) != 1:
            raise FemError(f".dat output of step {step} lacks the punch force total or holder displacement")
        (holder_u,) = group["HOLDER_REF"].values.values()
        # Reaction is the wedge's and opposes the downward punch motion: report the full-circle magnitude.
        die = group.get("RF_DIE")
        die_force = float(die.total[1] * WEDGE_TO_FULL_CIRCLE) if die is not None and die.total is not None \
            else math.nan
        states.append(StageState(float(step), float(-group["RF"].total[1] * WEDGE_TO_FULL_CIRCLE),
                                 float(holder_u[1]), group["BLANK"].values, die_force))
    return states


def _deformed_grid(model: Model, displacement: Mapping[int, np.ndarray]) -> np.ndarray:
    grid = model.blank_grid
    assert grid is not None
    xy = np.full(grid.shape + (2,), np.nan)
    for (i, j), nid in np.ndenumerate(grid):
        if nid == 0:
            continue  # CAX8 element centre: no node
        if nid not in displacement:
            raise FemError(f"blank node {nid} missing from the .dat displacement output")
        xy[i, j] = np.asarray(model.nodes[nid]) + displacement[nid][:2]
    return xy


def wall_thickness_profile(deformed: np.ndarray, window: int = 3) -> np.ndarray:
    """Thickness at each bottom-surface node: distance to the nearest top-surface segment nearby.

    Distance to the opposite surface (not to the node above) so that sheared node columns in bends do
    not read as thick.
    """
    bottom, top = deformed[:, 0], deformed[:, -1]
    n = len(bottom)
    thickness = np.empty(n)
    for i in range(n):
        lo, hi = max(0, i - window), min(n - 1, i + window)
        a, b = top[lo:hi], top[lo + 1:hi + 1]
        ab = b - a
        u = np.clip(np.einsum("ij,ij->i", bottom[i] - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
        thickness[i] = np.min(np.linalg.norm(a + u[:, None] * ab - bottom[i], axis=1))
    return thickness


# What the penalty contact may let the blank into the punch: the overlap is pressure / stiffness, 0.02 mm
# at 1,000 MPa with the 5e4 N/mm^3 penalty; a face outside the contact goes tenths of a mm deep.
PENETRATION_TOLERANCE_MM = 0.02


def punch_penetration_depths(points: np.ndarray, punch_uy_mm: float, config: FemConfig) -> np.ndarray:
    """How deep each point (x, y in mm) lies inside the punch displaced by `punch_uy_mm`; 0 outside.

    The punch is the rigid body on the left of its faceted profile (`tool_profiles`, the geometry the
    solver sees; the facets' chord sag on the edge radius is below 0.001 mm), closed along its top. It is
    convex, so an inside point's depth is its distance to the nearest facet line.
    """
    profile = np.asarray(tool_profiles(config)["PUNCH"], dtype=float) + [0.0, punch_uy_mm]
    # The top closes the body; the axis does not (the blank cannot cross it, and an axis edge would cap
    # the depth of the points next to it).
    corners = np.vstack([profile, [0.0, profile[-1, 1]]])
    start, tangent = corners[:-1], np.diff(corners, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    inward = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # left of the profile
    depth = np.einsum("pek,ek->pe", np.asarray(points, dtype=float)[:, None, :] - start[None], inward).min(axis=1)
    return np.clip(depth, 0.0, None)


@dataclass
class Penetration:
    """The deepest point of the blank's top surface inside the punch over a run's printed increments."""

    max_mm: float  # NaN when no increment printed both the blank and the punch
    stroke_mm: float = math.nan  # the punch's stroke at that increment
    time: float = math.nan  # its total time (step k ends at k + 1)
    initial_radius_mm: float = math.nan  # where the deepest node started on the flat blank
    increments: int = 0  # printed increments measured


def punch_penetration(blocks: Sequence[DatBlock], config: FemConfig, model: Model | None = None,
                      until_time: float = math.inf) -> Penetration:
    """Penetration of the blank's top (contact-side) nodes into the punch at every printed increment up
    to `until_time`: a check of the contact, which should keep it at the penalty's elastic overlap."""
    model = model or build_model(config)
    grid = model.blank_grid
    assert grid is not None
    top = [int(n) for n in grid[:, -1]]
    initial = np.array([model.nodes[n] for n in top])
    by_time: dict[float, dict[str, DatBlock]] = {}
    for block in blocks:
        if block.kind == "displacements" and block.node_set in ("BLANK", "PUNCH_REF"):
            by_time.setdefault(round(block.time, 9), {})[block.node_set] = block
    best = Penetration(math.nan)
    for time_, group in sorted(by_time.items()):
        if time_ > until_time + 1e-9 or len(group) < 2 or len(group["PUNCH_REF"].values) != 1:
            continue
        (punch_u,) = group["PUNCH_REF"].values.values()
        try:
            points = initial + np.array([group["BLANK"].values[n][:2] for n in top])
        except KeyError as exc:
            raise FemError(f"blank node {exc} missing from the .dat displacement output at time {time_}") from None
        depth = punch_penetration_depths(points, float(punch_u[1]), config)
        k = int(np.argmax(depth))
        if not depth[k] <= best.max_mm:  # also replaces the NaN of "nothing measured yet"
            best = Penetration(float(depth[k]), float(-punch_u[1]), time_, float(initial[k, 0]), best.increments)
        best.increments += 1
    return best


@dataclass
class FemResult:
    """One simulated BHF schedule (or prefix): observation rows 0..len(schedule), end-of-run measures."""

    bhf_schedule_kN: list[float]
    friction: float
    observations: np.ndarray  # (len(schedule) + 1, 4), row 0 = pre-measurement
    rim_draw_in_mm: float
    min_thickness_mm: float
    failed: bool
    message: str = ""
    wall_s: float = 0.0
    increments: int = 0
    complete: bool = False  # True when the schedule covers every stage (rewards are defined)
    transient: bool = False  # failed for a reason outside the model (time limit): not cached, retried
    # Deepest blank node inside the punch over the printed increments (`punch_penetration`); NaN unmeasured.
    max_punch_penetration_mm: float = math.nan
    # How the solve deviated from the config, e.g. the smaller increment of a retry after a ccx crash.
    solver_note: str = ""

    def rewards(self, config: FemConfig | None = None) -> np.ndarray:
        """Terminal reward vector (infeed, thickness) on the 0..10 scale (`reward_vector`)."""
        return reward_vector(self.rim_draw_in_mm, self.min_thickness_mm, self.failed, config)

    def to_dict(self) -> dict[str, Any]:
        return {"bhf_schedule_kN": list(self.bhf_schedule_kN), "friction": self.friction,
                "observations": np.asarray(self.observations).tolist(), "rim_draw_in_mm": self.rim_draw_in_mm,
                "min_thickness_mm": self.min_thickness_mm, "failed": self.failed, "message": self.message,
                "wall_s": self.wall_s, "increments": self.increments, "complete": self.complete,
                "transient": self.transient, "max_punch_penetration_mm": self.max_punch_penetration_mm,
                "solver_note": self.solver_note}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FemResult:
        try:
            return cls(bhf_schedule_kN=[float(v) for v in data["bhf_schedule_kN"]], friction=float(data["friction"]),
                       observations=np.asarray(data["observations"], dtype=float),
                       rim_draw_in_mm=float(data["rim_draw_in_mm"]), min_thickness_mm=float(data["min_thickness_mm"]),
                       failed=bool(data["failed"]), message=str(data.get("message", "")),
                       wall_s=float(data.get("wall_s", 0.0)), increments=int(data.get("increments", 0)),
                       complete=bool(data.get("complete", False)), transient=bool(data.get("transient", False)),
                       max_punch_penetration_mm=float(data.get("max_punch_penetration_mm", math.nan)),
                       solver_note=str(data.get("solver_note", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise FemError(f"stored FE result is malformed: {exc!r}") from exc


def reward_vector(rim_draw_in_mm: float, min_thickness_mm: float, failed: bool,
                  config: FemConfig | None = None) -> np.ndarray:
    """Terminal rewards (material efficiency, thickness) of one FE part, by the project's one reward
    function (`sim_node.process.terminal_rewards`): each term clipped into [0, 10], zeros when failed."""
    reward = (config or FemConfig()).reward_config()
    return reference_process.terminal_rewards(rim_draw_in_mm, min_thickness_mm, failed, reward)[0]


def observables_from_states(states: Sequence[StageState], bhf_schedule_kN: Sequence[float], friction: float,
                            config: FemConfig, model: Model | None = None) -> FemResult:
    """Observation rows after each control stage plus rim draw-in and minimum thickness at the last one.

    `states[0]` is the seating step; `states[k]` ends control stage k-1.
    """
    model = model or build_model(config)
    grid = model.blank_grid
    assert grid is not None
    rows = [[0.0, 0.0, 0.0, config.process.pre_stage_bhf_kN]]
    for state, bhf in zip(states[1:], bhf_schedule_kN, strict=False):
        ux = np.array([state.blank_displacement[int(n)][0] for n in grid.ravel() if n])
        # Blank holder offset relative to its seated position, clipped like the reference wrapper.
        offset = max(state.holder_uy_mm - states[0].holder_uy_mm, -0.25)
        rows.append([state.punch_force_N, float(-ux.mean()), offset, float(bhf)])
    last = states[-1].blank_displacement
    rim = [last[int(n)][0] for n in grid[-1, :]]
    thickness = wall_thickness_profile(_deformed_grid(model, last))
    min_thickness = float(thickness.min())
    # The one failure criterion (sim_node.process.failed_parts) on the punch force printed at stage ends.
    limits = (config.thickness_limit_mm, config.tearing_load_N)
    peak_force = max(row[0] for row in rows)
    torn = bool(reference_process.failed_parts(min_thickness, peak_force, *limits)[0])
    message = reference_process.failure_message(min_thickness, peak_force, *limits)
    return FemResult(list(map(float, bhf_schedule_kN)), float(friction), np.asarray(rows), float(-np.mean(rim)),
                     min_thickness, torn, message, complete=len(bhf_schedule_kN) == config.n_stages)


# ----------------------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """$MORL_FEM_CACHE, else ~/.cache/morl_control/fem."""
    return Path(os.environ.get("MORL_FEM_CACHE", Path.home() / ".cache" / "morl_control" / "fem"))


class FemSimulator:
    """Simulates BHF schedule prefixes with ccx behind an on-disk cache that survives restarts.

    The key is the BHF prefix, the friction coefficient and the config fingerprint. One run of a prefix
    of length L stores the results of all its prefixes 1..L (each step end is printed), so a repeated
    prefix is never solved twice. Writes are atomic (temp file + rename): concurrent simulators sharing a
    cache directory do not collide, and each solve runs in its own scratch directory.
    """

    def __init__(self, config: FemConfig | None = None, cache_dir: str | os.PathLike | None = None,
                 workdir: str | os.PathLike | None = None) -> None:
        self.config = config or FemConfig()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.workdir = workdir
        self.solves = 0
        self.cache_hits = 0

    def _key(self, prefix: Sequence[float], friction: float) -> str:
        text = json.dumps([self.config.fingerprint(), round(float(friction), 9), [round(v, 6) for v in prefix]])
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    def _path(self, prefix: Sequence[float], friction: float) -> Path:
        return self.cache_dir / f"{self._key(prefix, friction)}.json"

    def cached(self, bhf_prefix_kN: Sequence[float], friction: float) -> FemResult | None:
        """The stored result of this prefix, or None (an unreadable entry counts as missing)."""
        path = self._path([float(v) for v in bhf_prefix_kN], friction)
        try:
            return FemResult.from_dict(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, FemError):
            return None

    def store(self, result: FemResult) -> None:
        """Record a result under its prefix and friction (atomic; results solved elsewhere can be imported)."""
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        path = self._path(result.bhf_schedule_kN, result.friction)
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, prefix=".tmp_", suffix=".json")
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            json.dump(result.to_dict(), stream)
        os.replace(tmp, path)

    def simulate(self, bhf_prefix_kN: Sequence[float], friction: float) -> FemResult:
        """Result of a BHF prefix (kN) at this friction: from the cache, else one ccx run."""
        prefix = validate_schedule(bhf_prefix_kN, friction, self.config)
        hit = self.cached(prefix, friction)
        if hit is not None:
            self.cache_hits += 1
            return self.torn_before_the_solver_stopped(hit)
        self.solves += 1
        outcome = run_ccx(build_input_deck(prefix, friction, self.config), self.workdir, self.config)
        note = ""
        if outcome.crashed:
            # ccx 2.20 dies ("stack smashing detected") at some increments; a finer increment sequence
            # gets past it, at a result within the increment tolerance (docs/fem.md)
            retry = crash_retry_config(self.config)
            note = (f"ccx crashed ({outcome.message}); solved again with max increment "
                    f"{retry.solver.max_increment_mm:.4g} mm")
            self.solves += 1
            outcome = run_ccx(build_input_deck(prefix, friction, retry), self.workdir, retry)
        states = None
        message = f"solver failed: {outcome.message}" + (f" ({note})" if note else "")
        blocks: list[DatBlock] = []
        if outcome.ok:
            try:
                blocks = parse_dat(outcome.dat_text)
                states = stage_states(blocks, len(prefix) + 1)
            except FemError as exc:
                message = f"unreadable solver output: {exc}"
        if states is None:
            self._store_completed_prefixes(outcome.dat_text, prefix, friction, note)
            failed = FemResult(prefix, float(friction), np.full((len(prefix) + 1, 4), np.nan), math.nan, math.nan,
                               True, message, outcome.wall_s, outcome.increments, len(prefix) == self.config.n_stages,
                               transient=outcome.transient, solver_note=note)
            failed = self.torn_before_the_solver_stopped(failed)
            if not failed.transient:  # a run stopped from outside may well finish when left alone
                self.store(failed)
            return failed
        model = build_model(self.config)
        result = None
        for length in range(1, len(prefix) + 1):
            result = observables_from_states(states[:length + 1], prefix[:length], friction, self.config, model)
            result.wall_s, result.increments, result.solver_note = outcome.wall_s, outcome.increments, note
            result.max_punch_penetration_mm = punch_penetration(blocks, self.config, model, length + 1.0).max_mm
            self.store(result)
        assert result is not None
        return result

    def torn_before_the_solver_stopped(self, result: FemResult) -> FemResult:
        """A solve that stopped without a result, after its last finished stage had already failed the
        part by the criterion, is that torn part: the measures of that stage, NaN observations for the
        stages after it, and both messages (a necked wall is where the solver gives up). Any other
        result is returned as it is."""
        if not result.failed or result.transient or math.isfinite(result.rim_draw_in_mm):
            return result
        prefix = result.bhf_schedule_kN
        for length in range(len(prefix) - 1, 0, -1):  # the longest finished prefix decides
            done = self.cached(prefix[:length], result.friction)
            if done is None or not math.isfinite(done.rim_draw_in_mm):
                continue
            if not done.failed:
                return result
            rows = np.full((len(prefix) + 1, 4), np.nan)
            rows[:length + 1] = done.observations
            rows[:, 3] = [self.config.process.pre_stage_bhf_kN, *prefix]
            return dataclasses.replace(
                result, observations=rows, rim_draw_in_mm=done.rim_draw_in_mm,
                min_thickness_mm=done.min_thickness_mm, max_punch_penetration_mm=done.max_punch_penetration_mm,
                message=f"torn in stage {length} ({done.message}); {result.message} in stage {length + 1}")
        return result

    def _store_completed_prefixes(self, dat_text: str, prefix: list[float], friction: float, note: str = "") -> int:
        """After a failed solve, cache the shorter prefixes whose stages did finish (their step ends
        are in the .dat file before the failure); returns how many were stored."""
        try:
            blocks = parse_dat(dat_text)
        except FemError:
            return 0  # a damaged file salvages nothing
        for steps in range(len(prefix), 1, -1):  # seating + (steps - 1) finished stages
            try:
                states = stage_states(blocks, steps)
            except FemError:
                continue
            model = build_model(self.config)
            for length in range(1, steps):
                result = observables_from_states(states[:length + 1], prefix[:length], friction, self.config, model)
                result.max_punch_penetration_mm = punch_penetration(blocks, self.config, model, length + 1.0).max_mm
                result.solver_note = note
                self.store(result)
            return steps - 1
        return 0

    def simulate_actions(self, actions: Sequence[int], friction: float) -> FemResult:
        """Same as `simulate` with action indices 0..6 instead of forces."""
        return self.simulate(actions_to_bhf(actions, self.config), friction)


class FemEpisode:
    """One press episode on the FE backend, stage by stage (the press node's `backend: fem`).

    `reset(friction)` gives observation row 0; `step(action)` solves (or fetches) the prefix chosen so
    far and returns `(observation_row, reward (2,), done, info)` with the interface's info keys.
    A solver failure ends the episode at once as failed, with the solver's message in `info['message']`.
    """

    def __init__(self, simulator: FemSimulator | None = None) -> None:
        self.simulator = simulator or FemSimulator()
        self.actions: list[int] = []
        self.friction: float | None = None
        self.done = True

    @property
    def stage(self) -> int:
        return len(self.actions)

    def reset(self, friction: float) -> np.ndarray:
        validate_schedule([self.simulator.config.process.pre_stage_bhf_kN], friction, self.simulator.config)
        self.friction, self.actions, self.done = float(friction), [], False
        return np.array([0.0, 0.0, 0.0, self.simulator.config.process.pre_stage_bhf_kN])

    def step(self, action: int) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any]]:
        if self.done or self.friction is None:
            raise RuntimeError("FemEpisode.step called before reset() or after the episode ended")
        actions_to_bhf([action], self.simulator.config)  # validates the index before anything changes
        self.actions.append(int(action))
        result = self.simulator.simulate_actions(self.actions, self.friction)
        last = self.stage == self.simulator.config.n_stages
        self.done = last or result.failed and not math.isfinite(result.rim_draw_in_mm)
        info: dict[str, Any] = {"noise_free_observation": result.observations[-1].copy(), "friction": self.friction,
                                "failed": bool(result.failed), "message": result.message,
                                "solved": self.simulator.solves, "cache_hits": self.simulator.cache_hits}
        reward = np.zeros(2)
        if self.done:
            self.done = True
            info.update(rim_draw_in_mm=result.rim_draw_in_mm, min_thickness_mm=result.min_thickness_mm)
            if last:
                reward = result.rewards(self.simulator.config)
        return result.observations[-1].copy(), reward, self.done, info


class FemProcess:
    """The FE backend behind the fast model's interface (`DeepDrawingProcess`), one episode at a time.

    The press node's `backend: fem`. Friction is drawn per episode from the process config's
    distribution and the observations carry its measurement noise, from separate seeded streams as in
    the fast model. A failed solve fails the episode: the remaining stages are not solved, their
    observation is the last solved one repeated without noise, the reward is the zero vector and
    `info['message']` holds the solver's message (never a number in place of a result).
    """

    def __init__(self, process_config: reference_process.ProcessConfig | None = None,
                 fem_config: FemConfig | None = None, seed: int | None = None,
                 cache_dir: str | os.PathLike | None = None, workdir: str | os.PathLike | None = None) -> None:
        self.config = process_config or reference_process.ProcessConfig()
        self.fem_config = fem_config or FemConfig.for_process(self.config)
        self.fem_config.require_process(self.config)
        self.simulator = FemSimulator(self.fem_config, cache_dir=cache_dir, workdir=workdir)
        friction_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
        self._friction_rng = np.random.default_rng(friction_seed)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._episode = FemEpisode(self.simulator)
        self._failure: str | None = None  # the solver's message once a stage failed to solve
        self._last_row = np.zeros(4)
        self.stage = 0
        self.n = 0

    @property
    def friction(self) -> np.ndarray:
        if self._episode.friction is None:
            raise RuntimeError("call reset() first")
        return np.array([self._episode.friction])

    def reset(self, n: int = 1, friction: Any = None) -> np.ndarray:
        """Start one episode; returns the stage-0 observation (zeros, pre-stage BHF), shape (1, 4)."""
        if n != 1:
            raise ValueError(f"the FE backend runs one episode at a time (n = 1), got n = {n!r}")
        if friction is None:
            mu = float(reference_process.sample_friction(self.config, self._friction_rng, 1)[0])
        else:
            mu = float(np.asarray(friction, dtype=float).reshape(-1)[0])
        row = self._episode.reset(mu)
        self._failure, self._last_row, self.stage, self.n = None, row, 0, 1
        return row[None, :]

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any]]:
        """One stage with one action index: (obs (1, 4), reward (1, 2), done, info) as the fast model."""
        n_stages = self.fem_config.n_stages
        if self._episode.friction is None:
            raise RuntimeError("call reset() before step()")
        if self.stage >= n_stages:
            raise RuntimeError(f"episode finished after {n_stages} stages; call reset()")
        action = np.asarray(actions).reshape(-1)
        if action.shape != (1,):
            raise ValueError(f"the FE backend takes one action per step, got {np.asarray(actions).shape}")
        actions_to_bhf([action[0]], self.fem_config)  # a bad index is refused before anything changes
        self.stage += 1
        done = self.stage == n_stages
        info: dict[str, Any] = {"friction": self.friction}
        if self._failure is None:
            row, reward, _, step_info = self._episode.step(int(action[0]))
            if np.all(np.isfinite(row)):  # solved (a torn part is solved too); an unsolved stage is NaN
                self._last_row = row
                noisy = row + self._noise_rng.normal(size=row.shape) * self.config.noise_sigma
                info.update(noise_free_observation=row[None, :], failed=np.array([bool(step_info["failed"])]),
                            message=step_info["message"])
                if done:
                    info.update(rim_draw_in_mm=np.array([step_info["rim_draw_in_mm"]]),
                                min_thickness_mm=np.array([step_info["min_thickness_mm"]]))
                return noisy[None, :], np.asarray(reward, dtype=float)[None, :], done, info
            self._failure = step_info["message"]
        row = self._last_row
        info.update(noise_free_observation=row[None, :], failed=np.array([True]), message=self._failure)
        if done:
            info.update(rim_draw_in_mm=np.array([math.nan]), min_thickness_mm=np.array([math.nan]))
        return row[None, :].copy(), np.zeros((1, 2)), done, info
