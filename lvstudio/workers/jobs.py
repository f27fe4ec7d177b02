"""The per-frame job of batches, sweeps and series, and what makes a frame's output current.

:func:`fit_frame` runs in a worker (local or dask): it calls the fit function
(``lvstudio.api:fit_file`` by default, which writes the mesh, its report and markers
atomically), then writes the frame's *record* ``<output stem>.batch.json`` -- input path and
SHA-256, job key, time, key figures -- atomically, last. An output is current (``--resume``
skips it) when the output file and its record exist and the record's input hash and job key
equal the ones the frame would be run with now (:func:`is_current`). The job key hashes
everything that shapes the result: ``params.flat()``, the template (its SHA-256 when it is a
file: a previous frame's fit), the face ranges / labels, ``allow_invalid``, the output
format, the fit function and the LV Studio version.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

from lvstudio import __version__
from lvstudio.engine.atomic import write_json
from lvstudio.engine.params import FitParams, from_dict

from . import targets

DEFAULT_FIT = "lvstudio.api:fit_file"
RECORD_SUFFIX = ".batch.json"


def record_path(output: str | Path) -> Path:
    """The record written next to ``output`` (``heart_t00.vtu`` -> ``heart_t00.batch.json``)."""
    output = Path(output)
    return output.with_name(output.stem + RECORD_SUFFIX)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (:func:`lvstudio.api.file_sha256`, imported on use: the
    API pulls in the whole engine, which a caller that only plans jobs does not need)."""
    from lvstudio.api import file_sha256 as sha

    return sha(path)


def job_key(
    params: FitParams,
    *,
    template: str | None,
    faces: str | None,
    labels: list[int] | None,
    allow_invalid: bool,
    fmt: str,
    fit: str,
) -> str:
    """Hex SHA-256 of everything besides the input that determines a frame's output."""
    tpl: Any = template
    if template is not None and Path(template).is_file():
        tpl = {"file_sha256": file_sha256(template)}
    doc = {
        "params": params.flat(),
        "template": tpl,
        "faces": faces,
        "labels": labels,
        "allow_invalid": allow_invalid,
        "format": fmt,
        "fit": fit,
        "version": __version__,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def is_current(output: str | Path, input_sha256: str, key: str) -> dict | None:
    """The output's record if the output is current for this input and key, else ``None``."""
    output = Path(output)
    rec = record_path(output)
    if not output.is_file() or not rec.is_file():
        return None
    try:
        data = json.loads(rec.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if data.get("input_sha256") != input_sha256 or data.get("key") != key:
        return None
    return data


def key_figures(report: dict) -> dict[str, float | int | None]:
    """The figures a summary lists, from a fit report (:func:`lvstudio.engine.pipeline.fit_report`).

    Lengths are relative to the target's length scale ``L``; missing entries are ``None``.
    """

    def get(*path):
        d: Any = report
        for p in path:
            if not isinstance(d, dict) or p not in d:
                return None
            d = d[p]
        return d

    return {
        "inverted": get("quality", "inverted"),
        "min_quality": get("quality", "min"),
        "mean_quality": get("quality", "mean"),
        "fit_mean_rel": get("fit", "mean_rel"),
        "fit_max_rel": get("fit", "max_rel"),
        "hausdorff_m2t_rel": get("fit", "hausdorff_mesh_to_target_rel"),
        "hausdorff_t2m_rel": get("fit", "hausdorff_target_to_mesh_rel"),
        "volume_rel_error": get("volume", "rel_error"),
    }


def fit_frame(
    *,
    input: str,
    output: str,
    params: dict,
    input_sha256: str,
    key: str,
    faces: str | None = None,
    labels: list[int] | None = None,
    template: str | None = None,
    allow_invalid: bool = False,
    fit: str = DEFAULT_FIT,
) -> dict:
    """Fit one frame and write its record; returns the record.

    ``params`` is :meth:`FitParams.to_dict` (plain data, so that any executor can ship it);
    ``template`` is a tetrahedral mesh file to start from as it is (a warm start from another
    frame's fit; ``None``: ``params.template``, placed on the target); ``fit`` names a function
    with :func:`lvstudio.api.fit_file`'s signature that writes ``output`` (atomically) and
    returns the report.
    """
    t0 = time.perf_counter()
    mesh = None
    if template is not None:
        from lvstudio.engine.templates import read_tet_mesh

        mesh = read_tet_mesh(template)
    report = targets.resolve(fit)(
        input,
        output,
        faces=faces,
        labels=labels,
        params=from_dict(params),
        template=mesh,
        allow_invalid=allow_invalid,
    )
    record = {
        "input": str(input),
        "input_sha256": input_sha256,
        "key": key,
        "output": str(output),
        "template": template,
        "time_s": time.perf_counter() - t0,
        "figures": key_figures(report or {}),
        "version": __version__,
    }
    write_json(record_path(output), record, forbid=(input,))
    return record
