#!/usr/bin/env python3
"""Read an ilc-sweep results folder with the readers notebooks use (pyarrow, pandas, Polars, DuckDB) and
check that they agree with each other, with the manifest, and (if given) with the values the writer put in.

    read_results.py DIR [EXPECTED.json]

DIR is a results folder (DIR/jobs, DIR/curves, DIR/signals, DIR/_manifest). EXPECTED.json, written by the
Rust test that made DIR, holds row counts and some rows' values. Exit status 0 when every check passed;
a failed check raises AssertionError with what differed.
"""
import json
import math
import os
import sys

import duckdb
import pandas as pd
import polars as pl
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

TABLES = ("jobs", "curves", "signals")


def close(a, b):
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0) or a == b


def check(cond, what):
    if not cond:
        raise AssertionError(what)


def main():
    if len(sys.argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        return 2
    root = sys.argv[1]
    expected = json.load(open(sys.argv[2])) if len(sys.argv) == 3 else None
    manifest = json.load(open(os.path.join(root, "_manifest", "manifest.json")))
    committed = {t: sum(p["rows"] for p in manifest[f"{t}_parts"]) for t in TABLES}
    listed = {t: sorted(p["file"] for p in manifest[f"{t}_parts"]) for t in TABLES}
    norms = manifest["norms"]
    if expected:
        for t in TABLES:
            check(committed[t] == expected[t], f"manifest lists {committed[t]} {t} rows, writer made {expected[t]}")
        check(norms == expected["norms"], f"norms {norms}")

    # Bookkeeping is there (so ignoring it below means something): staged parts under DIR/_staging/ and
    # the lock; the table folders themselves hold only committed parts.
    staged = os.listdir(os.path.join(root, "_staging"))
    if expected and expected.get("planted_hidden"):
        check(len(staged) >= expected["planted_hidden"], f"expected planted staged parts, found {staged}")
        check(os.path.exists(os.path.join(root, "_lock")), "expected a held lock")
    for t in TABLES:
        names = sorted(os.listdir(os.path.join(root, t)))
        check(names == listed[t], f"{t}/ holds {names}, manifest lists {listed[t]}")

    # --- pyarrow: directory datasets skip '.' and '_' names; the files it reads are exactly the committed ones
    pa_tables = {}
    for t in TABLES:
        dataset = ds.dataset(os.path.join(root, t), format="parquet")
        names = sorted(os.path.basename(f) for f in dataset.files)
        check(names == listed[t], f"pyarrow reads {names} in {t}/, manifest lists {listed[t]}")
        table = pq.read_table(os.path.join(root, t))
        check(table.num_rows == committed[t], f"pyarrow {t}: {table.num_rows} rows, committed {committed[t]}")
        pa_tables[t] = table
        for f in dataset.files:
            kv = pq.ParquetFile(f).metadata.metadata
            check(kv[b"ilc_sweep.study_hash"].decode() == manifest["study_hash"], f"{f}: study hash")
            check(kv[b"ilc_sweep.study_text"].decode() == manifest["study_text"], f"{f}: study text")
            check(kv[b"ilc_sweep.table"].decode() == t, f"{f}: table name")
            check(int(kv[b"ilc_sweep.schema_version"]) == manifest["schema_version"], f"{f}: schema version")
            check(b"ilc_sweep.tool_version" in kv, f"{f}: tool version")
    js = pa_tables["jobs"].schema
    types = {
        "job_key": pa.string(),
        "law": pa.dictionary(pa.int32(), pa.string()),
        "termination": pa.dictionary(pa.int32(), pa.string()),
        "lp1": pa.float64(),
        "dt": pa.float64(),
        "n_samples": pa.int64(),
        "seed": pa.uint64(),
        "trials_to_tol": pa.int64(),
        "theorem_holds": pa.bool_(),
        "converged": pa.bool_(),
        "error": pa.string(),
    }
    for n in norms:
        types[f"final_err_{n}"] = pa.float64()
        types[f"best_err_{n}"] = pa.float64()
    for name, ty in types.items():
        check(js.field(name).type == ty, f"pyarrow jobs.{name}: {js.field(name).type}, expected {ty}")
    cs = pa_tables["curves"].schema
    check(cs.names == ["job_key", "trial"] + [f"err_{n}" for n in norms], f"curves columns {cs.names}")
    if committed["signals"]:
        check(pa_tables["signals"].schema.names[:3] == ["job_key", "trial", "t"], "signals columns")

    # --- pandas
    jobs_pd = pd.read_parquet(os.path.join(root, "jobs"))
    curves_pd = pd.read_parquet(os.path.join(root, "curves"))
    check(len(jobs_pd) == committed["jobs"] and len(curves_pd) == committed["curves"], "pandas row counts")
    check(isinstance(jobs_pd["law"].dtype, pd.CategoricalDtype), f"pandas law dtype {jobs_pd['law'].dtype}")
    check(jobs_pd["job_key"].is_unique, "pandas: job_key unique")
    merged = jobs_pd.merge(curves_pd, on="job_key", how="inner")
    check(len(merged) == committed["curves"], f"pandas join: {len(merged)} rows")

    # --- Polars: glob and directory scans
    jobs_pl = pl.read_parquet(os.path.join(root, "jobs", "*.parquet"))
    curves_pl = pl.scan_parquet(os.path.join(root, "curves") + os.sep).collect()
    signals_pl = pl.read_parquet(os.path.join(root, "signals", "*.parquet")) if committed["signals"] else None
    check(jobs_pl.height == committed["jobs"], f"polars jobs {jobs_pl.height}")
    check(curves_pl.height == committed["curves"], f"polars curves {curves_pl.height}")
    if signals_pl is not None:
        check(signals_pl.height == committed["signals"], f"polars signals {signals_pl.height}")
    check(jobs_pl.schema["law"] == pl.Categorical, f"polars law dtype {jobs_pl.schema['law']}")
    check(jobs_pl.schema["job_key"] == pl.String, "polars job_key dtype")
    check(jobs_pl.schema["seed"] == pl.UInt64, "polars seed dtype")
    per_job = curves_pl.group_by("job_key").agg(pl.len().alias("n"), pl.col("trial").min().alias("first"))
    joined = jobs_pl.join(per_job, on="job_key", how="inner")
    check(joined.height == per_job.height, "polars: every curve's job is in jobs")
    check((joined["first"] == 1).all(), "polars: curves start at trial 1")
    bad = joined.filter(pl.col("n") != pl.col("trials_run"))
    check(bad.height == 0, f"polars: curve length != trials_run for {bad.height} jobs")

    # --- DuckDB: read_parquet globs
    con = duckdb.connect()
    glob = {t: os.path.join(root, t, "*.parquet").replace("'", "''") for t in TABLES}
    for t in TABLES:
        if committed[t] == 0:
            continue
        n = con.execute(f"SELECT count(*) FROM read_parquet('{glob[t]}')").fetchone()[0]
        check(n == committed[t], f"duckdb {t}: {n} rows, committed {committed[t]}")
    desc = {r[0]: r[1] for r in con.execute(f"DESCRIBE SELECT * FROM read_parquet('{glob['jobs']}')").fetchall()}
    for name, ty in {"job_key": "VARCHAR", "law": "VARCHAR", "seed": "UBIGINT", "trials_to_tol": "BIGINT",
                     "lp1": "DOUBLE", "theorem_holds": "BOOLEAN"}.items():
        check(desc[name] == ty, f"duckdb jobs.{name}: {desc[name]}, expected {ty}")
    n_join = con.execute(
        f"SELECT count(*) FROM read_parquet('{glob['jobs']}') j JOIN read_parquet('{glob['curves']}') c USING (job_key)"
    ).fetchone()[0]
    check(n_join == committed["curves"], f"duckdb join {n_join}")
    n_distinct = con.execute(f"SELECT count(DISTINCT job_key) FROM read_parquet('{glob['jobs']}')").fetchone()[0]
    check(n_distinct == committed["jobs"], "duckdb: no duplicated job")

    if expected:
        check_values(expected, jobs_pd, jobs_pl, con, glob, curves_pl, signals_pl, norms)
    print(f"read_results: OK ({committed['jobs']} jobs, {committed['curves']} curve rows, "
          f"{committed['signals']} signal rows; pyarrow {pa.__version__}, pandas {pd.__version__}, "
          f"polars {pl.__version__}, duckdb {duckdb.__version__})")
    return 0


def check_values(expected, jobs_pd, jobs_pl, con, glob, curves_pl, signals_pl, norms):
    check(int(jobs_pd["error"].notna().sum()) == expected["failed"], "pandas: failed jobs")
    check(int(jobs_pl["converged"].sum()) == expected["converged"], "polars: converged jobs")
    n_null = con.execute(f"SELECT count(*) FROM read_parquet('{glob['jobs']}') WHERE trials_to_tol IS NULL").fetchone()[0]
    check(n_null == expected["jobs"] - expected["converged"], f"duckdb: {n_null} null trials_to_tol")
    for row in expected["sample_jobs"]:
        key = row["job_key"]
        p = jobs_pd[jobs_pd["job_key"] == key]
        check(len(p) == 1, f"pandas: job {key}")
        p = p.iloc[0]
        q = jobs_pl.filter(pl.col("job_key") == key).row(0, named=True)
        d_cur = con.execute(f"SELECT * FROM read_parquet('{glob['jobs']}') WHERE job_key = ?", [key])
        d = dict(zip([c[0] for c in d_cur.description], d_cur.fetchone()))
        for col, want in row.items():
            for reader, got in (("pandas", p[col]), ("polars", q[col]), ("duckdb", d[col])):
                if got is not None and not isinstance(got, str) and pd.isna(got):
                    got = None
                if isinstance(want, float) or (isinstance(got, float) and want is not None):
                    ok = close(None if got is None else float(got), want)
                elif isinstance(want, bool) or want is None:
                    ok = (got is None and want is None) or (got is not None and bool(got) == want)
                elif isinstance(want, int):
                    ok = got is not None and int(got) == want
                else:
                    ok = str(got) == want
                check(ok, f"{reader}: job {key} {col} = {got!r}, expected {want!r}")
    for row in expected["sample_curves"]:
        q = curves_pl.filter((pl.col("job_key") == row["job_key"]) & (pl.col("trial") == row["trial"])).row(0, named=True)
        for n in norms:
            check(close(q[f"err_{n}"], row[f"err_{n}"]), f"polars curve {row} got {q}")
    for row in expected["sample_signals"]:
        q = signals_pl.filter((pl.col("job_key") == row["job_key"]) & (pl.col("trial") == row["trial"])).sort("t")
        for col, want in row.items():
            if col in ("job_key", "trial"):
                continue
            got = q[col].to_list()
            check(len(got) == len(want) and all(close(a, b) for a, b in zip(got, want)), f"polars signal {col}: {got} vs {want}")


if __name__ == "__main__":
    sys.exit(main())
