//! References loaded from CSV and .npy files, sampled on the plant's grid.

use std::path::Path;

use ilc_study::Study;

const MIMO: &str = r#"
[study]
name = "mimo"
[sampling]
dt = 0.5
horizon = 1.0
[[plants]]
name = "two-by-two"
kind = "continuous"
A = [[-1, 0], [0, -2]]
B = [[1, 0], [0, 1]]
C = [[1, 0], [0, 1]]
D = [[0.5, 0], [0, 0.5]]
[[references]]
name = "from-csv"
kind = "csv"
path = "data/yd.csv"
[[references]]
name = "from-npy"
kind = "npy"
path = "yd.npy"
[[laws]]
law = "p-type"
gains.lp1 = 0.5
"#;

#[test]
fn csv_with_a_time_column_and_npy_feed_every_output() {
    use ndarray::array;
    use ndarray_npy::WriteNpyExt;
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("data")).unwrap();
    std::fs::write(
        dir.path().join("data/yd.csv"),
        "# made by hand\ntime,y0,y1\n0,1,10\n0.5,2,20\n1.0,3,30\n",
    )
    .unwrap();
    array![[1.5f64, -1.0], [2.5, -2.0], [3.5, -3.0]]
        .write_npy(std::fs::File::create(dir.path().join("yd.npy")).unwrap())
        .unwrap();
    let s = Study::from_toml(MIMO, &dir.path().join("mimo.toml"), dir.path())
        .unwrap_or_else(|e| panic!("{e}"));
    let jobs: Vec<_> = s.jobs().collect();
    assert_eq!(jobs.len(), 2);
    let csv = jobs[0]
        .reference
        .sample(jobs[0].sampling.dt, jobs[0].sampling.n_samples, 2)
        .unwrap();
    assert_eq!(csv, vec![vec![1.0, 2.0, 3.0], vec![10.0, 20.0, 30.0]]);
    let npy = jobs[1].reference.sample(0.5, 3, 2).unwrap();
    assert_eq!(npy, vec![vec![1.5, 2.5, 3.5], vec![-1.0, -2.0, -3.0]]);
    // a grid the file was not made for is refused, not resampled
    assert!(jobs[0].reference.sample(0.25, 5, 2).is_err());
    assert!(jobs[0].reference.sample(0.5, 3, 1).is_err());
    // keys depend on the samples, not on the file name or format
    std::fs::write(dir.path().join("data/yd.csv"), "1.5,-1\n2.5,-2\n3.5,-3\n").unwrap();
    let e = Study::from_toml(MIMO, &dir.path().join("mimo.toml"), dir.path()).unwrap_err();
    assert!(
        e.to_string()
            .contains("references[1]: is the same signal as references[0]"),
        "{e}"
    );
}

#[test]
fn a_csv_with_one_column_too_few_is_refused_with_the_plant_named() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("data")).unwrap();
    std::fs::write(dir.path().join("data/yd.csv"), "1\n2\n3\n").unwrap();
    let text = MIMO.replace(
        "[[references]]\nname = \"from-npy\"\nkind = \"npy\"\npath = \"yd.npy\"\n",
        "",
    );
    let e = Study::from_toml(&text, Path::new("mimo.toml"), dir.path())
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "mimo.toml:17:8: references[0].path: has 1 column(s) but plants[0] (`two-by-two`) has 2 output(s); give one column per output"
    );
}

#[test]
fn a_damaged_npy_file_is_refused_with_what_is_wrong_with_it() {
    use ndarray::Array1;
    use ndarray_npy::WriteNpyExt;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("yd.npy");
    let mut good = Vec::new();
    Array1::from(vec![0.5f64; 3]).write_npy(&mut good).unwrap();
    let text = MIMO
        .replace(
            "[[references]]\nname = \"from-csv\"\nkind = \"csv\"\npath = \"data/yd.csv\"\n",
            "",
        )
        .replace("A = [[-1, 0], [0, -2]]", "A = [[-1]]")
        .replace("B = [[1, 0], [0, 1]]", "B = [[1]]")
        .replace("C = [[1, 0], [0, 1]]", "C = [[1]]")
        .replace("D = [[0.5, 0], [0, 0.5]]", "D = [[0.5]]");
    Study::from_toml(&text, Path::new("mimo.toml"), dir.path()).unwrap_err();
    std::fs::write(&path, &good).unwrap();
    Study::from_toml(&text, Path::new("mimo.toml"), dir.path()).unwrap();
    let cases: [(&str, Vec<u8>, &str); 3] = [
        (
            "truncated",
            good[..good.len() - 8].to_vec(),
            "the file ends before the data its header describes (truncated?)",
        ),
        (
            "extra bytes",
            [good.as_slice(), &[0u8; 16]].concat(),
            "16 bytes follow the data its header describes",
        ),
        (
            "three dimensions",
            {
                let mut v = Vec::new();
                ndarray::Array3::from_elem((3, 1, 1), 0.5f64)
                    .write_npy(&mut v)
                    .unwrap();
                v
            },
            "it has 3 dimensions",
        ),
    ];
    for (what, bytes, why) in cases {
        std::fs::write(&path, bytes).unwrap();
        let e = Study::from_toml(&text, Path::new("mimo.toml"), dir.path())
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!("mimo.toml:17:8: references[0].path: yd.npy is not a 1-D or 2-D .npy array of float64/float32: {why}"),
            "{what}"
        );
    }
}

#[test]
fn a_csv_whose_first_row_mixes_numbers_and_text_is_refused_not_skipped_as_a_header() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("data")).unwrap();
    let text = MIMO.replace(
        "[[references]]\nname = \"from-npy\"\nkind = \"npy\"\npath = \"yd.npy\"\n",
        "",
    );
    // Four rows for a three-sample grid: read as a header and three rows, this passed.
    std::fs::write(dir.path().join("data/yd.csv"), "0.5,1O\n1,10\n2,20\n3,30\n").unwrap();
    let e = Study::from_toml(&text, Path::new("mimo.toml"), dir.path())
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "mimo.toml:17:8: references[0].path: data/yd.csv line 1 column 2: `1O` is not a number, \
         and the line is no header either (column 1 is the number `0.5`); a header line names \
         every column with text, a data row has a number in every column"
    );
    // A header of names only is fine.
    std::fs::write(dir.path().join("data/yd.csv"), "y0,y1\n1,10\n2,20\n3,30\n").unwrap();
    Study::from_toml(&text, Path::new("mimo.toml"), dir.path()).unwrap_or_else(|e| panic!("{e}"));
}
