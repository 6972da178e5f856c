"""What a page of ``GET /jobs`` costs as a user's catalog grows.

    python benchmarks/catalog_list.py                         # 1,000 and 5,000 jobs, SQLite
    python benchmarks/catalog_list.py --jobs 20000 --database-url postgresql+psycopg://...
    python benchmarks/catalog_list.py --json benchmarks/results/catalog_list.json

Fills a fresh catalog with ``--jobs`` finished jobs of one user (the demo's spec, a summary of the
demo's size, half tagged ``even`` and half ``odd``), then times three pages of 50 through the API
in process (FastAPI's TestClient, the whole request but no network): the newest, the newest tagged
``even``, and a page 1,000 jobs deep sorted by a metric. Medians of ``--repeats``.
Until 2026-12-21 a page read every job of the user, with its spec and summary, to filter tags and
cut the page in Python: 1.8-2.0 s a page at 5,000 jobs on SQLite; the filter, the count and the page
are SQL now, and the tags a table of their own (``service.catalog.JobTag``).
Prints a table, then one JSON line per catalog size.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import uuid

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUERIES = {"newest": {"limit": 50}, "tagged": {"limit": 50, "tag": "even"},
           "deep, by metric": {"limit": 50, "sort": "-max_pressure_pa", "offset": 1000}}


def demo_like_summary():
    """A summary of the size of the demo's (4.8 KB of JSON): three stages of rows of numbers."""
    row = {name: 0.123456789 for name in ("svf", "pressure_top_pa", "pressure_bottom_pa", "contacts_per_fibre",
                                          "sphere_contacts_per_fibre", "wall_gap_m")}
    return {"status": "completed", "max_pressure_pa": 5052.7, "settled_svf": 0.1,
            "stages": [{"kind": kind, "rows": [row] * 8} for kind in ("deposit", "compress", "unload")]}


def fill(catalog, jobs):
    """Add ``jobs`` finished jobs of a new user; returns the user's token."""
    from sqlalchemy import select

    from engine.spec import Spec
    from service.catalog import Job, User, indexed_fields
    try:
        from service.catalog import tag_rows
    except ImportError:             # a build before the tag table (run from its checkout, to compare)
        tag_rows = None

    with open(os.path.join(ROOT, "examples", "demo.json")) as f:
        spec_doc = json.load(f)
    spec = Spec.model_validate(spec_doc)
    columns = indexed_fields(spec)
    summary = demo_like_summary()
    name = f"bench-{uuid.uuid4().hex[:8]}"
    token = catalog.add_user(name)
    with catalog.session() as s, s.begin():
        owner = s.scalar(select(User).where(User.name == name))
        for k in range(jobs):
            tags = ["even" if k % 2 == 0 else "odd"]
            indexed = {} if tag_rows is None else {"tag_rows": tag_rows(tags)}
            s.add(Job(owner_id=owner.id, spec=spec_doc, tags=tags, status="successful", summary=summary,
                      max_pressure_pa=1000.0 + k, **columns, **indexed))
    return token


def measure(jobs, repeats, database_url=None):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as folder:
        settings = Settings(data_dir=folder, database_url=database_url or "", broker_url="")
        app = create_app(settings)
        token = fill(app.state.catalog, jobs)
        client = TestClient(app)
        headers = {"Authorization": f"Bearer {token}"}
        out = {"jobs": jobs, "database": app.state.catalog.engine.dialect.name}
        for name, params in QUERIES.items():
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                r = client.get("/jobs", headers=headers, params=params)
                times.append(time.perf_counter() - started)
                r.raise_for_status()
            out[name] = {"median_ms": 1e3 * statistics.median(times), "total": r.json()["total"],
                         "page": len(r.json()["jobs"])}
        app.state.catalog.engine.dispose()
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, nargs="+", default=[1000, 5000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--database-url", help="an empty database to fill (default: a fresh SQLite file)")
    parser.add_argument("--json", metavar="PATH", help="also append the JSON lines to this file")
    args = parser.parse_args(argv)
    results = [measure(n, args.repeats, args.database_url) for n in args.jobs]
    print(f"{'jobs':>7} {'database':>10} " + " ".join(f"{name + ' ms':>18}" for name in QUERIES))
    for r in results:
        print(f"{r['jobs']:>7} {r['database']:>10} " + " ".join(f"{r[name]['median_ms']:>18.1f}" for name in QUERIES))
    lines = [json.dumps(r) for r in results]
    for line in lines:
        print(line)
    if args.json:
        with open(args.json, "a") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
