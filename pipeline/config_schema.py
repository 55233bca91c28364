"""Generate ``workflows/config/config.schema.yaml`` (JSON Schema) from the config dataclasses.

The dataclasses in :mod:`pipeline.config` are the single source of truth: their field types,
defaults and the trailing comment of each field (its documentation, with the unit) become the
schema that Snakemake's ``validate()`` and the CLI's ``--config`` loader apply. Regenerate with
``python -m pipeline.config_schema > workflows/config/config.schema.yaml``; a test fails when the
committed file is stale.
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import re
import typing
from typing import Any

import yaml

from pipeline import config as C

__all__ = ["render", "schema"]

_FIELD_RE = re.compile(r"^\s+(\w+):\s*[^=#]+(?:=[^#]*)?#\s*(.+)$")


def _comments(cls: type) -> dict[str, str]:
    out = {}
    for line in inspect.getsource(cls).splitlines():
        m = _FIELD_RE.match(line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def _dataclass_schema(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    docs = _comments(cls)
    props: dict[str, Any] = {}
    defaults = cls()  # every config has defaults
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(tp):
            sub = _dataclass_schema(tp)
            sub["description"] = (tp.__doc__ or f.name).strip().splitlines()[0]
            props[f.name] = sub
            continue
        entry: dict[str, Any]
        if isinstance(tp, type) and issubclass(tp, enum.Enum):
            entry = {"type": "string", "enum": [m.value for m in tp], "default": value.value}
        elif tp is bool:
            entry = {"type": "boolean", "default": value}
        elif tp is int:
            entry = {"type": "integer", "default": value}
        elif tp is float:
            entry = {"type": "number", "default": value}
        else:
            entry = {"type": "string", "default": value}
        if f.name in docs:
            entry["description"] = docs[f.name]
        props[f.name] = entry
    return {"type": "object", "additionalProperties": False, "properties": props}


def schema() -> dict[str, Any]:
    build = _dataclass_schema(C.BuildConfig)
    build["description"] = "Mapping (RAVEL) settings: fields of pipeline.config.BuildConfig, on top of the preset."
    build["properties"]["preset"]["enum"] = sorted(C.PRESETS)
    build["properties"]["preset"].pop("enum")  # chains like 'fast+no-msf' are allowed
    build["properties"]["preset"]["pattern"] = "^[a-z0-9-]+(\\+[a-z0-9-]+)*$"
    sections = {
        "sim": (C.SimConfig, "Simulated worlds (pipeline.config.SimConfig)."),
        "paths": (C.PathsConfig, "Node-path query streams (pipeline.config.PathsConfig)."),
        "localize": (C.LocalizeConfig, "BPL localization (pipeline.config.LocalizeConfig)."),
        "navigate": (C.NavigateConfig, "BASS navigation (pipeline.config.NavigateConfig)."),
        "evaluate": (C.EvaluateConfig, "Evaluation (pipeline.config.EvaluateConfig)."),
        "reconstruct": (C.ReconstructConfig, "SfM on the exported database (pipeline.config.ReconstructConfig)."),
    }
    props: dict[str, Any] = {
        "datadir": {"type": "string", "default": "data", "description": "Folder for generated worlds and runs."},
        "worlds": {
            "type": "array",
            "items": {"type": "string", "pattern": "^(home|commercial)-[0-9]+$"},
            "default": ["home-0"],
            "description": "Simulated worlds to generate and map (home-K, commercial-K).",
        },
        "methods": {
            "type": "object",
            "additionalProperties": {
                "oneOf": [
                    {"type": "string", "pattern": "^[a-z0-9-]+(\\+[a-z0-9-]+)*$"},
                    {
                        "type": "object",
                        "properties": {
                            "preset": {"type": "string", "pattern": "^[a-z0-9-]+(\\+[a-z0-9-]+)*$"},
                            "set": {
                                "type": "object",
                                "propertyNames": {"pattern": "^[a-z_]+\\.[a-z_]+$"},
                                "additionalProperties": {"type": ["number", "string", "boolean"]},
                            },
                        },
                        "required": ["preset"],
                        "additionalProperties": False,
                    },
                ]
            },
            "default": {"ravel": "fast"},
            "description": (
                "Method name -> build preset (chain presets with '+'), or {preset: P, set: {section.field: value}} "
                "for a variant of a preset (hyperparameter sensitivity)."
            ),
        },
        "images": {
            "type": "string",
            "description": "Nightly builds (workflows/nightly.smk): the plain photo folder to map.",
        },
        "run": {
            "type": "string",
            "description": "Nightly builds: the run directory every night's build brings up to date.",
        },
        "nightly_preset": {
            "type": "string",
            "pattern": "^[a-z0-9-]+(\\+[a-z0-9-]+)*$",
            "default": "fast",
            "description": "Nightly builds: the build preset.",
        },
        "nightly_gc": {
            "type": "boolean",
            "default": True,
            "description": "Nightly builds: run `pipeline gc RUN` after each build (deletes removed images' files).",
        },
        "conditions": {
            "type": "array",
            "items": {"type": "string", "enum": ["clean", "noise"]},
            "default": ["clean"],
            "description": "Mapping conditions: clean images, or the paper's +noise perturbations.",
        },
        "localize_conditions": {
            "type": "array",
            "items": {"type": "string", "enum": ["clean", "rotation", "rot+gauss", "rot+poisson", "rot+crop"]},
            "default": ["clean"],
            "description": "Query-stream perturbations for localization replay.",
        },
        "localize_methods": {
            "type": "array",
            "items": {"type": "string"},
            "default": ["bpl"],
            "description": "Localization methods (bpl and baselines) replayed on every stream.",
        },
        "localize_jobs": {
            "type": "string",
            "enum": ["method", "stream"],
            "default": "method",
            "description": "Snakemake jobs per localization replay: method = one per stream, query condition and "
            "method (each a `pipeline localize` a user can rerun), stream = one per stream and query condition "
            "replaying all its methods in one process (for benchmarks with thousands of short replays).",
        },
        "map_jobs": {
            "type": "string",
            "enum": ["stage", "run"],
            "default": "stage",
            "description": "Snakemake jobs per map: stage = one per stage (each a `build --until STAGE` a user "
            "can rerun), run = one per map (all stages in one process; for benchmarks with hundreds of maps).",
        },
        "noise_worlds": {
            "type": "array",
            "items": {"type": "string", "pattern": "^(home|commercial)-[0-9]+$"},
            "description": "Worlds mapped under the +noise condition (default: every world).",
        },
        "replay_streams": {
            "type": "array",
            "items": {"type": "string", "enum": ["stream", "path", "view"]},
            "default": ["stream"],
            "description": "Query streams replayed: stream = the simulator's continuous trajectories "
            "(sim.streams of them), path = node-path streams (paths.paths of them, the paper's protocol), "
            "view = their map-view twins (the map's own photo at each node: the paper's perturbation protocol).",
        },
        "noise_methods": {
            "type": "array",
            "items": {"type": "string"},
            "description": "Methods (keys of methods) mapped under the +noise condition (default: every method).",
        },
        "localize_perturbed_worlds": {
            "type": "array",
            "items": {"type": "string", "pattern": "^(home|commercial)-[0-9]+$"},
            "description": "Worlds whose streams are replayed under the perturbed query conditions (default: every world).",
        },
        "localize_perturbed_methods": {
            "type": "array",
            "items": {"type": "string"},
            "description": "Localization methods replayed on perturbed query streams (default: localize_methods).",
        },
        "posed_collections": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    "kind": {"type": "string", "enum": ["kitti", "colmap", "csv"]},
                    "source": {"type": "string"},
                    "images": {"type": "string"},
                },
                "required": ["kind", "source"],
                "additionalProperties": False,
            },
            "default": {},
            "description": (
                "Real posed collections mapped and evaluated with pose ground truth (`pipeline posegt`): "
                "name -> {kind: kitti|colmap|csv, source: folder or CSV, images: photos (colmap/csv)}."
            ),
        },
        "replay_maps": {
            "type": "array",
            "items": {"type": "string", "pattern": "^(clean|noise)/[a-z0-9-]+$"},
            "description": (
                "Maps the localization replay runs on, as CONDITION/METHOD (e.g. clean/ravel); "
                "default: every map of the benchmark."
            ),
        },
        "navigate_episodes": {
            "type": "integer",
            "default": 10,
            "minimum": 1,
            "description": "Snakemake `navigate_all`: BASS episodes per map.",
        },
        "navigation": {
            "type": "object",
            "additionalProperties": False,
            "description": "Snakemake `navigation_report` (workflows/navigation.smk): the BASS navigation benchmark.",
            "properties": {
                "episodes": {"type": "integer", "minimum": 1, "default": 20, "description": "Episodes per job."},
                "worlds": {
                    "type": "array",
                    "items": {"type": "string", "pattern": "^(home|commercial)-[0-9]+$"},
                    "description": "Worlds of the main variants (default: worlds).",
                },
                "ablation_worlds": {
                    "type": "array",
                    "items": {"type": "string", "pattern": "^(home|commercial)-[0-9]+$"},
                    "description": "Worlds of the ablations (default: the first world).",
                },
                "variants": {
                    "type": "object",
                    "additionalProperties": {"type": "object"},
                    "description": "Main variants: name -> navigate.* fields (e.g. {controller: privileged}).",
                },
                "ablations": {
                    "type": "object",
                    "additionalProperties": {"type": "object"},
                    "description": "Ablations: name -> navigate.* fields (e.g. {path_mode: hops}).",
                },
                "report": {
                    "type": "string",
                    "default": "navigation",
                    "description": "Report folder under reports_dir.",
                },
            },
        },
        "report_name": {
            "type": "string",
            "default": "paper",
            "pattern": "^[a-z0-9-]+$",
            "description": "Snakemake `paper` target: name of the report folder under reports_dir.",
        },
        "reports_dir": {"type": "string", "default": "reports", "description": "Where reports are written."},
        "report_summary": {
            "type": "string",
            "description": (
                "Snakemake `paper`: a Markdown file passed to `report --summary` (the report's 'How this was "
                "produced' section); unset = the generated provenance only."
            ),
        },
        "localization_summary": {
            "type": "string",
            "description": "Snakemake `localization_report`: the same as report_summary for the localization report.",
        },
        "build": build,
    }
    for key, (cls, desc) in sections.items():
        s = _dataclass_schema(cls)
        s["description"] = desc
        props[key] = s
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "pipeline workflow configuration",
        "description": "Generated from pipeline/config.py by `python -m pipeline.config_schema`; do not edit.",
        "type": "object",
        "additionalProperties": False,
        "properties": props,
    }


def render() -> str:
    header = "# Generated from pipeline/config.py by `python -m pipeline.config_schema`; do not edit by hand.\n"
    return header + yaml.safe_dump(schema(), sort_keys=False, width=120)


if __name__ == "__main__":
    print(render(), end="")
