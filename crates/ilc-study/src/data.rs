//! Loading reference samples from CSV and .npy files (one column per plant output).

use std::path::Path;

/// Samples read from a file.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Loaded {
    /// A time column (`t` or `time` in a CSV header), if present.
    pub time: Option<Vec<f64>>,
    /// `columns[j][i]`: output j at sample i.
    pub columns: Vec<Vec<f64>>,
}

/// Reads a CSV file: comma-separated numbers, one row per sample; an optional first line of
/// column names, none of them a number (a column named `t` or `time` is the time column,
/// checked against the grid and not an output); blank lines and lines starting with `#` are
/// skipped. Any other line with a field that is not a number is an error naming the line and
/// the column, the first line included when it mixes numbers and text.
pub(crate) fn load_csv(path: &Path, shown: &str) -> Result<Loaded, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {shown}: {}", io_words(&e)))?;
    let mut header: Option<Vec<String>> = None;
    let mut rows: Vec<Vec<f64>> = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed: Result<Vec<f64>, _> = cells.iter().map(|c| c.parse::<f64>()).collect();
        match parsed {
            Ok(v) => {
                if let Some(first) = rows.first() {
                    if v.len() != first.len() {
                        return Err(format!(
                            "{} line {}: {} columns, earlier rows have {}",
                            shown,
                            lineno + 1,
                            v.len(),
                            first.len()
                        ));
                    }
                }
                if let Some((j, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                    return Err(format!(
                        "{} line {} column {}: {x} is not a finite number",
                        shown,
                        lineno + 1,
                        j + 1
                    ));
                }
                rows.push(v);
            }
            Err(_) if rows.is_empty() && header.is_none() => {
                // A header names every column: a line mixing numbers and text is a damaged data
                // row (a typo in the first sample), not column names to skip.
                if let Some(num) = cells.iter().position(|c| c.parse::<f64>().is_ok()) {
                    let bad = cells
                        .iter()
                        .position(|c| c.parse::<f64>().is_err())
                        .unwrap_or(0);
                    return Err(format!(
                        "{} line {} column {}: `{}` is not a number, and the line is no header \
                         either (column {} is the number `{}`); a header line names every \
                         column with text, a data row has a number in every column",
                        shown,
                        lineno + 1,
                        bad + 1,
                        cells[bad],
                        num + 1,
                        cells[num]
                    ));
                }
                header = Some(
                    cells
                        .iter()
                        .map(|c| c.trim_matches('"').to_lowercase())
                        .collect(),
                );
            }
            Err(_) => {
                let bad = cells
                    .iter()
                    .position(|c| c.parse::<f64>().is_err())
                    .unwrap_or(0);
                return Err(format!(
                    "{} line {} column {}: `{}` is not a number",
                    shown,
                    lineno + 1,
                    bad + 1,
                    cells[bad]
                ));
            }
        }
    }
    if rows.is_empty() {
        return Err(format!("{} has no data rows", shown));
    }
    let ncols = rows[0].len();
    if let Some(h) = &header {
        if h.len() != ncols {
            return Err(format!(
                "{}: the header names {} columns but the rows have {}",
                shown,
                h.len(),
                ncols
            ));
        }
    }
    let time_col = header
        .as_ref()
        .and_then(|h| h.iter().position(|c| c == "t" || c == "time"));
    let mut time = None;
    let mut columns = Vec::new();
    for j in 0..ncols {
        let col: Vec<f64> = rows.iter().map(|r| r[j]).collect();
        if Some(j) == time_col {
            time = Some(col);
        } else {
            columns.push(col);
        }
    }
    if columns.is_empty() {
        return Err(format!("{} has a time column but no output column", shown));
    }
    Ok(Loaded { time, columns })
}

/// An I/O error in words without the OS error number (stable across platforms).
fn io_words(e: &std::io::Error) -> String {
    match e.kind() {
        std::io::ErrorKind::NotFound => {
            "no such file (paths are relative to the study file)".to_owned()
        }
        std::io::ErrorKind::PermissionDenied => "permission denied".to_owned(),
        _ => e.to_string(),
    }
}

/// Reads a .npy file of f64 (or f32) values: shape (N,) for one output or (N, m) for m.
pub(crate) fn load_npy(path: &Path, shown: &str) -> Result<Loaded, String> {
    use ndarray::{Array1, Array2};
    use ndarray_npy::{ReadNpyError, ReadNpyExt};
    let open =
        || std::fs::File::open(path).map_err(|e| format!("cannot read {shown}: {}", io_words(&e)));
    type Reader = fn(std::fs::File) -> Result<Vec<Vec<f64>>, ReadNpyError>;
    let readers: [Reader; 4] = [
        |f| {
            Array2::<f64>::read_npy(f)
                .map(|a| a.columns().into_iter().map(|c| c.to_vec()).collect())
        },
        |f| Array1::<f64>::read_npy(f).map(|a| vec![a.to_vec()]),
        |f| {
            Array2::<f32>::read_npy(f).map(|a| {
                a.columns()
                    .into_iter()
                    .map(|c| c.iter().map(|v| f64::from(*v)).collect())
                    .collect()
            })
        },
        |f| Array1::<f32>::read_npy(f).map(|a| vec![a.iter().map(|v| f64::from(*v)).collect()]),
    ];
    let mut errors = Vec::new();
    let mut read = None;
    for r in readers {
        match r(open()?) {
            Ok(c) => {
                read = Some(c);
                break;
            }
            Err(e) => errors.push(e),
        }
    }
    let Some(columns) = read else {
        // Each attempt fails on the shape or the dtype it does not expect; the error of the
        // attempt that matched both (truncated data, a bad header) is the one that says why.
        let why = errors
            .iter()
            .find(|e| {
                !matches!(
                    e,
                    ReadNpyError::WrongNdim(..) | ReadNpyError::WrongDescriptor(_)
                )
            })
            .map(|e| match e {
                ReadNpyError::MissingData => {
                    "the file ends before the data its header describes (truncated?)".to_string()
                }
                ReadNpyError::ExtraBytes(n) => {
                    format!("{n} bytes follow the data its header describes")
                }
                // a header parse error spans several lines; a diagnostic is one
                other => other
                    .to_string()
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" "),
            })
            .or_else(|| {
                errors.iter().find_map(|e| match e {
                    ReadNpyError::WrongNdim(_, k) if *k != 1 && *k != 2 => {
                        Some(format!("it has {k} dimensions"))
                    }
                    _ => None,
                })
            })
            .or_else(|| {
                errors.iter().find_map(|e| match e {
                    ReadNpyError::WrongDescriptor(d) => Some(format!("its dtype is {d}")),
                    _ => None,
                })
            })
            .unwrap_or_else(|| "it cannot be read".to_string());
        return Err(format!(
            "{shown} is not a 1-D or 2-D .npy array of float64/float32: {why}"
        ));
    };
    if columns.is_empty() || columns[0].is_empty() {
        return Err(format!("{} holds no samples", shown));
    }
    for (j, c) in columns.iter().enumerate() {
        if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(format!(
                "{}: sample {i} of column {j} is {v}, not a finite number",
                shown
            ));
        }
    }
    Ok(Loaded {
        time: None,
        columns,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn csv_with_header_and_time_column() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("yd.csv");
        let mut f = std::fs::File::create(&p).unwrap();
        writeln!(f, "# generated").unwrap();
        writeln!(f, "t, y0, y1").unwrap();
        writeln!(f, "0, 1, 2").unwrap();
        writeln!(f, "0.5, 3, 4").unwrap();
        drop(f);
        let l = load_csv(&p, "x.csv").unwrap();
        assert_eq!(l.time, Some(vec![0.0, 0.5]));
        assert_eq!(l.columns, vec![vec![1.0, 3.0], vec![2.0, 4.0]]);
    }

    #[test]
    fn csv_errors_name_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.csv");
        std::fs::write(&p, "1,2\n3,x\n").unwrap();
        let e = load_csv(&p, "x.csv").unwrap_err();
        assert!(e.contains("line 2 column 2"), "{e}");
        std::fs::write(&p, "1,2\n3\n").unwrap();
        assert!(load_csv(&p, "x.csv").unwrap_err().contains("1 columns"));
        assert!(load_csv(&dir.path().join("missing.csv"), "missing.csv")
            .unwrap_err()
            .contains("cannot read"));
    }

    #[test]
    fn a_first_line_mixing_numbers_and_text_is_an_error_not_a_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("yd.csv");
        // the second sample of the first row has a letter O for a zero: it was dropped as a header
        std::fs::write(&p, "# samples\n0.5,1O\n1,2\n3,4\n").unwrap();
        let e = load_csv(&p, "yd.csv").unwrap_err();
        assert_eq!(
            e,
            "yd.csv line 2 column 2: `1O` is not a number, and the line is no header either \
             (column 1 is the number `0.5`); a header line names every column with text, a data \
             row has a number in every column"
        );
        // the same after a header, and any later non-numeric row, name their line and column
        std::fs::write(&p, "t,y\nx,1\n0,2\n").unwrap();
        let e = load_csv(&p, "yd.csv").unwrap_err();
        assert!(
            e.starts_with("yd.csv line 2 column 1: `x` is not a number"),
            "{e}"
        );
        std::fs::write(&p, "t,y\n0,1\n0.5,2\n1,two\n").unwrap();
        let e = load_csv(&p, "yd.csv").unwrap_err();
        assert!(
            e.starts_with("yd.csv line 4 column 2: `two` is not a number"),
            "{e}"
        );
        // a header of names only is still one, whatever the names
        std::fs::write(&p, "y 1, 2nd output\n1,2\n3,4\n").unwrap();
        let l = load_csv(&p, "yd.csv").unwrap();
        assert_eq!(
            (l.time, l.columns),
            (None, vec![vec![1.0, 3.0], vec![2.0, 4.0]])
        );
    }

    #[test]
    fn npy_one_and_two_dimensional() {
        use ndarray::{array, Array1};
        use ndarray_npy::WriteNpyExt;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        array![[1.0f64, 2.0], [3.0, 4.0], [5.0, 6.0]]
            .write_npy(std::fs::File::create(&p).unwrap())
            .unwrap();
        let l = load_npy(&p, "a.npy").unwrap();
        assert_eq!(l.columns, vec![vec![1.0, 3.0, 5.0], vec![2.0, 4.0, 6.0]]);
        Array1::from(vec![1.0f32, 2.0])
            .write_npy(std::fs::File::create(&p).unwrap())
            .unwrap();
        assert_eq!(load_npy(&p, "a.npy").unwrap().columns, vec![vec![1.0, 2.0]]);
        std::fs::write(&p, b"not numpy").unwrap();
        assert!(load_npy(&p, "a.npy").is_err());
    }
}
