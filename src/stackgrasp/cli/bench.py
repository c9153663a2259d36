"""``stackgrasp bench ...``: benchmarks that print figures (never unit tests)."""

from __future__ import annotations

import click

from stackgrasp.utils.io import write_json_atomic


@click.group("bench")
def bench_group() -> None:
    """Time the package's hot paths; each prints a table and ratios to a baseline from the same run."""


@bench_group.command("geometry")
@click.option("--boxes", "n_iou", default=1000, show_default=True, help="N for the N x N rbox_iou timing.")
@click.option("--nms-boxes", "n_nms", default=1000, show_default=True, help="Boxes for the NMS timing.")
@click.option("--repeats", default=5, show_default=True, help="Timed runs per operation (median reported).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_geometry(n_iou: int, n_nms: int, repeats: int, json_path: str | None) -> None:
    """rbox_iou and rbox_nms: exact (shapely) vs fast (torch) path."""
    from stackgrasp.benchmarks.geometry import run_geometry_benchmark

    result = run_geometry_benchmark(n_iou=n_iou, n_nms=n_nms, repeats=repeats)
    click.echo(result.table())
    if json_path:
        write_json_atomic(json_path, result.to_json())
