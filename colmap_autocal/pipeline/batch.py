"""Many scene folders at once on a Dask scheduler: :func:`run_batch`.

Every scene goes through :func:`run_scene` as one Dask task, on a
``distributed.LocalCluster`` of this machine (processes, one thread each) or on any
scheduler the caller connects to.  A task never raises: an AutocalError, or any other
exception, comes back as a failed row holding its one-line message, so one broken
scene never stops the others.  The summary table (CSV and HTML, written atomically) is
checked against every scene folder before any task is submitted.
"""

from __future__ import annotations

import contextlib
import csv
import html
import io
import logging
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from threadpoolctl import threadpool_limits

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import check_outputs_apart, check_writable, resolved, write_text_atomic
from colmap_autocal.pipeline.scene import SceneOptions, run_scene

logger = logging.getLogger(__name__)

SUMMARY_CSV = "batch_summary.csv"
SUMMARY_HTML = "batch_summary.html"
CONNECT_SECONDS = 30.0  # a scheduler that does not answer within this is reported, not waited for
OK, FAILED = "ok", "failed"


@dataclass(frozen=True)
class BatchOptions:
    """How a batch runs: the options of every scene, where it runs, where the summary goes."""

    scene: SceneOptions = field(default_factory=SceneOptions)
    scheduler: str | None = None  # a Dask scheduler address; None: a LocalCluster on this machine
    workers: int = 2  # worker processes of the LocalCluster (ignored with a scheduler)
    summary_dir: Path = Path(".")


@dataclass(frozen=True)
class SceneRow:
    """One line of the summary table; the numbers are None for a failed scene."""

    scene: str
    status: str  # OK or FAILED
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    affine_certified: bool | None = None
    metric_certified: bool | None = None
    handeye_certified: bool | None = None  # None: no robot log in the scene
    handeye_residual_linf_rad: float | None = None
    seconds: float = 0.0
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.status == OK


COLUMNS = tuple(f.name for f in fields(SceneRow))


@dataclass(frozen=True)
class BatchResult:
    """The rows in the order the scenes were given, and the summary files."""

    rows: tuple[SceneRow, ...]
    summary_csv: Path
    summary_html: Path
    seconds: float

    @property
    def failed(self) -> tuple[SceneRow, ...]:
        return tuple(row for row in self.rows if not row.ok)


def summary_paths(summary_dir: str | Path) -> dict[str, Path]:
    folder = Path(summary_dir)
    return {"batch summary CSV": folder / SUMMARY_CSV, "batch summary HTML": folder / SUMMARY_HTML}


def check_batch(scenes: Sequence[str | Path], summary_dir: str | Path) -> None:
    """AutocalError before any work: no scenes, a scene given twice, or a summary on, in or unwritable."""
    if not scenes:
        raise AutocalError("no scene folders given")
    seen: dict[Path, str] = {}
    for scene in scenes:
        key = resolved(scene)
        if key in seen:
            raise AutocalError(f"the scene folder is given twice (also as {seen[key]})", scene)
        seen[key] = str(scene)
    outputs = summary_paths(summary_dir)
    check_outputs_apart(outputs, {f"scene folder {scene}": scene for scene in scenes})
    for label, path in outputs.items():
        check_writable(path, label)


def one_line(error: BaseException) -> str:
    """The message of an error on one line; other than AutocalError, named by its type."""
    text = str(error) if isinstance(error, AutocalError) else f"{type(error).__name__}: {error}"
    return " ".join(text.split())


def _finite(value) -> float | None:
    return None if value is None or not math.isfinite(float(value)) else float(value)


def row_from_report(scene: str, report: dict, seconds: float) -> SceneRow:
    K = report["K"]
    handeye = report.get("handeye") or {}
    return SceneRow(
        scene=scene, status=OK, fx=float(K[0][0]), fy=float(K[1][1]), cx=float(K[0][2]), cy=float(K[1][2]),
        affine_certified=bool(report["affine"]["certified"]), metric_certified=bool(report["metric"]["certified"]),
        handeye_certified=bool(handeye["certified"]) if handeye else None,
        handeye_residual_linf_rad=_finite(handeye.get("residual_linf_rad")), seconds=seconds,
    )


def run_scene_task(scene: str, options: SceneOptions) -> SceneRow:
    """The Dask task: one scene, one row, never an exception.

    One BLAS/OpenMP thread and one hand-eye process: the cluster already runs a task per
    core, and a task's own threads or processes would only oversubscribe them.
    """
    start = time.perf_counter()
    try:
        with threadpool_limits(limits=1):
            result = run_scene(scene, replace(options, handeye_workers=1))
        return row_from_report(scene, result.report, time.perf_counter() - start)
    except Exception as error:  # noqa: BLE001 - any failure is this scene's row, never the batch's
        logger.warning("scene %s failed: %s", scene, one_line(error))
        return SceneRow(scene=scene, status=FAILED, seconds=time.perf_counter() - start, error=one_line(error))


@contextlib.contextmanager
def batch_client(options: BatchOptions) -> Iterator:
    """A distributed.Client on ``options.scheduler``, or on a LocalCluster closed on exit."""
    from distributed import Client, LocalCluster  # deferred: a heavy import only batches need

    if options.scheduler is not None:
        try:
            client = Client(options.scheduler, timeout=CONNECT_SECONDS)
        except (OSError, TimeoutError, ValueError) as error:
            raise AutocalError(f"cannot connect to the Dask scheduler {options.scheduler} ({one_line(error)})") from None
        with client:
            yield client
        return
    if options.workers < 1:
        raise AutocalError(f"--workers must be at least 1, got {options.workers}")
    # The scheduler's web server (dashboard, health) always starts: on a free local port, since the
    # default fixed one clashes between batches (dashboard_address=None still takes it).
    with LocalCluster(n_workers=options.workers, threads_per_worker=1, processes=True,
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
        yield client


def run_batch(scenes: Sequence[str | Path], options: BatchOptions = BatchOptions(), client=None,
              on_row: Callable[[SceneRow], None] | None = None) -> BatchResult:
    """Run every scene as a Dask task and write the summary table; ``on_row`` hears each finished scene.

    ``client``: a connected distributed.Client to use (left open); None connects as
    ``options`` says and closes what it started.
    """
    start = time.perf_counter()
    names = [str(scene) for scene in scenes]
    check_batch(names, options.summary_dir)
    with (contextlib.nullcontext(client) if client is not None else batch_client(options)) as active:
        rows = _gather_rows(active, names, options.scene, on_row or (lambda row: None))
    result_rows = tuple(rows[name] for name in names)
    paths = summary_paths(options.summary_dir)
    csv_path, html_path = paths["batch summary CSV"], paths["batch summary HTML"]
    write_text_atomic(csv_path, summary_csv(result_rows))
    write_text_atomic(html_path, summary_html(result_rows))
    logger.info("batch: %d scenes, %d failed", len(result_rows), sum(not row.ok for row in result_rows))
    return BatchResult(rows=result_rows, summary_csv=csv_path, summary_html=html_path,
                       seconds=time.perf_counter() - start)


def _gather_rows(client, names: list[str], options: SceneOptions, on_row: Callable[[SceneRow], None]
                 ) -> dict[str, SceneRow]:
    from distributed import as_completed

    # Absolute paths: a worker's current folder is not ours.  pure=False: a unique task key, so a
    # scene submitted again (its folder may have changed since) or by another batch runs again.
    futures = {client.submit(run_scene_task, os.path.abspath(name), options, pure=False): name for name in names}
    rows: dict[str, SceneRow] = {}
    try:
        for future in as_completed(futures):
            name = futures[future]
            try:
                row = replace(future.result(), scene=name)
            except Exception as error:  # noqa: BLE001 - a worker that died: the task never returned its row
                row = SceneRow(scene=name, status=FAILED, error=f"the Dask task failed: {one_line(error)}")
            rows[name] = row
            on_row(row)
    finally:
        client.cancel(list(futures))  # an interrupted batch leaves no task running on a shared scheduler
    return rows


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def summary_csv(rows: Sequence[SceneRow]) -> str:
    """The table as CSV: a header of COLUMNS, empty cells for what a scene does not have."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_cell(getattr(row, column)) for column in COLUMNS])
    return out.getvalue()


def summary_html(rows: Sequence[SceneRow]) -> str:
    """The table as a self-contained HTML page, failed scenes marked."""
    header = "".join(f"<th>{html.escape(column)}</th>" for column in COLUMNS)
    body = "\n".join(
        f'<tr class="{row.status}">' + "".join(f"<td>{html.escape(_cell(getattr(row, c)))}</td>" for c in COLUMNS) + "</tr>"
        for row in rows
    )
    failed = sum(not row.ok for row in rows)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>colmap-autocal batch summary</title>
<style>body{{font-family:sans-serif}} table{{border-collapse:collapse}} td,th{{border:1px solid #bbb;padding:2px 6px}}
tr.failed td{{background:#fdd}}</style></head>
<body><h1>colmap-autocal batch summary</h1><p>{len(rows)} scene(s), {failed} failed.</p>
<table><thead><tr>{header}</tr></thead><tbody>
{body}
</tbody></table></body></html>
"""


def summary_text(rows: Sequence[SceneRow]) -> str:
    """The table for a terminal: one line per scene, columns aligned."""
    header = ("scene", "status", "fx", "fy", "cx", "cy", "affine", "metric", "hand-eye", "residual rad", "s", "error")
    table = [header] + [
        (row.scene, row.status, *(_cell(v) for v in (row.fx, row.fy, row.cx, row.cy, row.affine_certified,
                                                      row.metric_certified, row.handeye_certified,
                                                      row.handeye_residual_linf_rad)),
         f"{row.seconds:.1f}", row.error)
        for row in rows
    ]
    widths = [max(len(line[i]) for line in table) for i in range(len(header) - 1)]
    return "\n".join(("  ".join(cell.ljust(width) for cell, width in zip(line, widths)) + "  " + line[-1]).rstrip()
                     for line in table)
