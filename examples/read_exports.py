#!/usr/bin/env python3
"""Read a folder of `pumpbench export --format parquet` files as one pandas table.

    pip install pandas pyarrow
    pumpbench export run1.mcap --topic /cycle/qav --format parquet --output exports/run1.parquet
    pumpbench export run2.mcap --topic /cycle/qav --format parquet --output exports/run2.parquet
    python3 examples/read_exports.py exports/

Every file's columns are typed (f64, i64, boolean, text; nullable) and every topic has
`t_run_s`, the run time in s; the same folder reads in polars (`pl.read_parquet("exports/*.parquet")`),
DuckDB (`SELECT * FROM 'exports/*.parquet'`) or Spark (`spark.read.parquet("exports/")`).
Prints each column's type and, for /cycle/qav exports, the mean Q_av per file (for
/signal/q_measured, the mean calibrated Q).
"""

import sys
from pathlib import Path

import pandas as pd


def main(folder):
    files = sorted(Path(folder).glob("*.parquet"))
    if not files:
        print(f"no .parquet files in {folder}", file=sys.stderr)
        return 1
    # Nullable dtypes: a boolean column with gaps (`calibrated` on /model/q rows) stays
    # boolean instead of becoming `object`.
    df = pd.concat(
        [pd.read_parquet(f, dtype_backend="numpy_nullable").assign(file=f.name) for f in files],
        ignore_index=True,
    )
    print(f"{len(files)} files, {len(df)} rows")
    for name, dtype in df.dtypes.items():
        print(f"  {name}: {dtype}")
    if "q_ul_s" in df and "calibrated" in df:
        q = df[df["calibrated"].fillna(False)]
        print(q.groupby("file")["q_ul_s"].mean().to_string())
    if "q_av_measured_ul_s" in df:
        means = df.groupby("file")[["q_av_measured_ul_s", "q_av_model_ul_s"]].mean()
        print(means.to_string())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "."))
