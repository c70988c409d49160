//! Snapshot tests of the messages for bad study files: each case changes a valid study in
//! one way and records the exact text a user would see.

use std::path::Path;

use ilc_study::{Shard, ShardSpec, Study};

const BASE: &str = r#"[study]
name = "base"

[sampling]
dt = 0.01
horizon = 2.0

[[plants]]
name = "regular"
kind = "continuous"
A = [[-2, 3], [0, 1]]
B = [[1], [0]]
C = [[2, 0]]
D = [[1]]

[[references]]
name = "sine"
kind = "sine"
amplitude = 1
frequency = "5 rad/s"

[[laws]]
law = "fast"
gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }

[run]
max_trials = 20
"#;

/// Loads `text` as `bad.toml` with data files resolved in `dir`, expecting failure.
fn error_in(text: &str, dir: &Path) -> String {
    match Study::from_toml(text, Path::new("bad.toml"), dir) {
        Ok(s) => panic!(
            "study unexpectedly valid ({} jobs):\n{text}",
            s.job_count().unwrap_or(0)
        ),
        Err(e) => e.to_string(),
    }
}

fn error(text: &str) -> String {
    error_in(text, Path::new("."))
}

fn replace(from: &str, to: &str) -> String {
    assert!(BASE.contains(from), "{from:?} not in base");
    BASE.replacen(from, to, 1)
}

#[test]
fn base_study_is_valid() {
    let s = Study::from_toml(BASE, Path::new("base.toml"), Path::new(".")).unwrap();
    assert_eq!(s.job_count().unwrap(), 1);
}

#[test]
fn toml_syntax_error() {
    insta::assert_snapshot!(error(&replace("name = \"base\"", "name = \"base")));
}

#[test]
fn wrong_type() {
    insta::assert_snapshot!(error(&replace(
        "max_trials = 20",
        "max_trials = \"twenty\""
    )));
}

#[test]
fn unknown_key_suggests_the_closest() {
    insta::assert_snapshot!(error(&replace(
        "max_trials = 20",
        "max_trials = 20\ntolerence = 1e-6"
    )));
}

#[test]
fn unknown_key_in_a_plant() {
    insta::assert_snapshot!(error(&replace("D = [[1]]", "D = [[1]]\nx_0 = [0, 0]")));
}

#[test]
fn unknown_gain_name() {
    insta::assert_snapshot!(error(&replace("ld2 = 0.1 }", "ldd2 = 0.1 }")));
}

#[test]
fn unknown_law() {
    insta::assert_snapshot!(error(&replace("law = \"fast\"", "law = \"fats\"")));
}

#[test]
fn empty_grid() {
    insta::assert_snapshot!(error(&replace("lp1 = 0.3", "lp1 = []")));
}

#[test]
fn linspace_with_two_values() {
    insta::assert_snapshot!(error(&replace("lp1 = 0.3", "lp1 = { linspace = [0, 1] }")));
}

#[test]
fn count_not_positive() {
    insta::assert_snapshot!(error(&replace(
        "lp1 = 0.3",
        "lp1 = { linspace = [0, 1, 0] }"
    )));
}

#[test]
fn dt_not_positive() {
    insta::assert_snapshot!(error(&replace("dt = 0.01", "dt = 0")));
}

#[test]
fn horizon_not_whole_steps() {
    insta::assert_snapshot!(error(&replace("horizon = 2.0", "horizon = 2.005")));
}

#[test]
fn horizon_and_samples_both() {
    insta::assert_snapshot!(error(&replace(
        "horizon = 2.0",
        "horizon = 2.0\nsamples = 201"
    )));
}

#[test]
fn non_square_a() {
    insta::assert_snapshot!(error(&replace(
        "A = [[-2, 3], [0, 1]]",
        "A = [[-2, 3], [0, 1], [1, 1]]"
    )));
}

#[test]
fn ragged_matrix_row() {
    insta::assert_snapshot!(error(&replace(
        "A = [[-2, 3], [0, 1]]",
        "A = [[-2, 3], [0]]"
    )));
}

#[test]
fn shape_mismatch_b() {
    insta::assert_snapshot!(error(&replace("B = [[1], [0]]", "B = [[1], [0], [2]]")));
}

#[test]
fn shape_mismatch_c_and_d() {
    insta::assert_snapshot!(error(&replace(
        "C = [[2, 0]]\nD = [[1]]",
        "C = [[2, 0, 1]]\nD = [[1, 0]]"
    )));
}

#[test]
fn nan_gain() {
    insta::assert_snapshot!(error(&replace("lp1 = 0.3", "lp1 = nan")));
}

#[test]
fn inf_gain_in_a_list() {
    insta::assert_snapshot!(error(&replace("lp1 = 0.3", "lp1 = [0.1, inf]")));
}

#[test]
fn missing_csv() {
    let text = replace(
        "kind = \"sine\"\namplitude = 1\nfrequency = \"5 rad/s\"",
        "kind = \"csv\"\npath = \"data/missing.csv\"",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn csv_of_the_wrong_length() {
    let dir = tempfile::tempdir().unwrap();
    let rows: String = (0..150)
        .map(|i| format!("{}\n", (i as f64 * 0.01).sin()))
        .collect();
    std::fs::write(dir.path().join("yd.csv"), rows).unwrap();
    let text = replace(
        "kind = \"sine\"\namplitude = 1\nfrequency = \"5 rad/s\"",
        "kind = \"csv\"\npath = \"yd.csv\"",
    );
    insta::assert_snapshot!(error_in(&text, dir.path()));
}

#[test]
fn csv_time_column_off_grid() {
    let dir = tempfile::tempdir().unwrap();
    let rows: String = std::iter::once("t,y\n".to_owned())
        .chain((0..201).map(|i| format!("{},{}\n", i as f64 * 0.011, 0.0)))
        .collect();
    std::fs::write(dir.path().join("yd.csv"), rows).unwrap();
    let text = replace(
        "kind = \"sine\"\namplitude = 1\nfrequency = \"5 rad/s\"",
        "kind = \"csv\"\npath = \"yd.csv\"",
    );
    insta::assert_snapshot!(error_in(&text, dir.path()));
}

#[test]
fn duplicate_plant_names() {
    let text = replace(
        "[[references]]",
        "[[plants]]\nname = \"regular\"\nkind = \"transfer-function\"\nnum = [1]\nden = [1, 1]\n\n[[references]]",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn logspace_with_a_non_positive_bound() {
    insta::assert_snapshot!(error(&replace(
        "lp1 = 0.3",
        "lp1 = { logspace = [0, 1, 5] }"
    )));
}

#[test]
fn random_draw_without_a_seed() {
    insta::assert_snapshot!(error(&replace(
        "lp1 = 0.3",
        "lp1 = { uniform = [0, 1], n = 10 }"
    )));
}

#[test]
fn reference_output_the_plant_lacks() {
    insta::assert_snapshot!(error(&replace(
        "amplitude = 1",
        "amplitude = 1\noutput = 1"
    )));
}

#[test]
fn zipped_gains_of_unequal_length() {
    let text = replace(
        "gains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }",
        "zip = [[\"lp1\", \"ld1\"]]\ngains = { lp1 = [0.1, 0.2, 0.3], ld1 = [0.1, 0.2], lp2 = 0.2, ld2 = 0.1 }",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn constraint_with_an_unknown_name() {
    let text = replace(
        "law = \"fast\"",
        "law = \"fast\"\nconstraints = [\"lp2 <= lp3\"]",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn constraints_that_drop_every_point() {
    let text = replace(
        "law = \"fast\"",
        "law = \"fast\"\nconstraints = [\"lp2 > lp1\"]",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn gain_the_law_does_not_take() {
    let text = replace("law = \"fast\"", "law = \"p-type\"");
    insta::assert_snapshot!(error(&text));
}

#[test]
fn missing_gain() {
    insta::assert_snapshot!(error(&replace(", ld2 = 0.1 }", " }")));
}

#[test]
fn frequency_without_unit() {
    insta::assert_snapshot!(error(&replace("frequency = \"5 rad/s\"", "frequency = 5")));
}

#[test]
fn unknown_unit() {
    insta::assert_snapshot!(error(&replace("amplitude = 1", "amplitude = \"30 degs\"")));
}

#[test]
fn piecewise_values_count() {
    let text = replace(
        "kind = \"sine\"\namplitude = 1\nfrequency = \"5 rad/s\"",
        "kind = \"piecewise-constant\"\nbreakpoints = [0.4, 0.8]\nvalues = [0, 1]",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn signals_without_trials() {
    insta::assert_snapshot!(error(&format!("{BASE}\n[output]\nrecord = \"signals\"\n")));
}

#[test]
fn signal_trial_beyond_max_trials() {
    insta::assert_snapshot!(error(&format!(
        "{BASE}\n[output]\nrecord = \"signals\"\nsignal_trials = [1, 25]\n"
    )));
}

#[test]
fn replicates_without_perturbation() {
    insta::assert_snapshot!(error(&format!("{BASE}\n[perturbation]\nreplicates = 5\n")));
}

#[test]
fn perturbation_without_seed() {
    insta::assert_snapshot!(error(&format!(
        "{BASE}\n[perturbation]\nnoise_sigma = 0.01\n"
    )));
}

#[test]
fn scalar_gains_on_a_non_square_plant() {
    insta::assert_snapshot!(error(&replace(
        "B = [[1], [0]]\nC = [[2, 0]]\nD = [[1]]",
        "B = [[1, 0], [0, 1]]\nC = [[2, 0]]\nD = [[1, 0]]"
    )));
}

#[test]
fn continuous_keys_on_a_discrete_plant() {
    insta::assert_snapshot!(error(&replace(
        "kind = \"continuous\"",
        "kind = \"discrete\"\ndt = 0.01"
    )));
}

#[test]
fn improper_transfer_function() {
    let text = replace(
        "kind = \"continuous\"\nA = [[-2, 3], [0, 1]]\nB = [[1], [0]]\nC = [[2, 0]]\nD = [[1]]",
        "kind = \"transfer-function\"\nnum = [1, 0, 0]\nden = [1, 1]",
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn missing_study_name_and_no_laws() {
    let text = BASE.replacen("[study]\nname = \"base\"\n", "", 1).replacen(
        "[[laws]]\nlaw = \"fast\"\ngains = { lp1 = 0.3, ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }\n",
        "",
        1,
    );
    insta::assert_snapshot!(error(&text));
}

#[test]
fn overlapping_law_entries() {
    let text = format!("{BASE}\n[[laws]]\nlaw = \"fast\"\ngains = {{ lp1 = [0.3, 0.4], ld1 = 0.1, lp2 = 0.2, ld2 = 0.1 }}\n");
    insta::assert_snapshot!(error(&text));
}

#[test]
fn several_errors_are_all_reported_in_file_order() {
    let text = replace("dt = 0.01", "dt = -1").replacen("max_trials = 20", "max_trials = 0", 1);
    let text = text.replacen("lp1 = 0.3", "lp1 = { range = [0, 1, -0.1] }", 1);
    insta::assert_snapshot!(error(&text));
}

#[test]
fn shard_index_not_below_count() {
    insta::assert_snapshot!("5/4".parse::<ShardSpec>().unwrap_err().to_string());
}

#[test]
fn shard_zero_of_zero() {
    insta::assert_snapshot!("0/0".parse::<ShardSpec>().unwrap_err().to_string());
}

#[test]
fn shard_auto_outside_slurm() {
    insta::assert_snapshot!(Shard::from_slurm(|_| None).unwrap_err().to_string());
}

#[test]
fn constraint_nested_too_deep() {
    // Without a limit, parsing recursed once per `not` and overflowed the stack (an abort).
    let deep = format!("{}lp1 > 0", "not ".repeat(100));
    insta::assert_snapshot!(error(&replace(
        "ld2 = 0.1 }",
        &format!("ld2 = 0.1 }}\nconstraints = [\"{deep}\"]")
    )));
}

#[test]
fn constraint_too_long() {
    let long = format!("lp1{} > 0", " + 1".repeat(600));
    insta::assert_snapshot!(error(&replace(
        "ld2 = 0.1 }",
        &format!("ld2 = 0.1 }}\nconstraints = [\"{long}\"]")
    )));
}

#[test]
fn generated_grid_with_repeated_values() {
    // Equal values are the same jobs twice: the run used to stop at the second with a store error.
    insta::assert_snapshot!(error(&replace(
        "lp1 = 0.3",
        "lp1 = { linspace = [1, 1.0000000000000002, 5] }"
    )));
}

#[test]
fn generated_grid_that_overflows() {
    insta::assert_snapshot!(error(&replace(
        "lp1 = 0.3",
        "lp1 = { linspace = [1e308, 1.7e308, 3] }"
    )));
}

#[test]
fn frequency_that_overflows_in_rad_per_s() {
    insta::assert_snapshot!(error(&replace("\"5 rad/s\"", "\"1e308 Hz\"")));
}

#[test]
fn reference_that_overflows_on_the_grid() {
    insta::assert_snapshot!(error(&replace(
        "amplitude = 1",
        "amplitude = 1e308\noffset = 1e308"
    )));
}

#[test]
fn norm_exponents_too_long_to_name_a_column() {
    insta::assert_snapshot!(error(&replace(
        "max_trials = 20",
        "max_trials = 20\nnorms = [1e300]\nlambdas = [1e-300]"
    )));
}

#[test]
fn horizon_not_whole_steps_of_a_dt_grid_larger_than_the_check_cap() {
    // More than 10^6 (dt, horizon) pairs used to skip the check: the jobs ran with N = 0.
    insta::assert_snapshot!(error(&replace(
        "dt = 0.01",
        "dt = { linspace = [0.01, 0.02, 1000001] }"
    )));
}

#[test]
fn constraints_that_drop_every_point_of_a_large_grid() {
    // Over 10^7 points the check was skipped: `check` said ok (0 jobs) and `run` did nothing.
    insta::assert_snapshot!(error(
        &replace(
            "lp1 = 0.3, ld1 = 0.1",
            "lp1 = { linspace = [0, 1, 100000] }, ld1 = { linspace = [0, 1, 101] }"
        )
        .replace("ld2 = 0.1 }", "ld2 = 0.1 }\nconstraints = [\"lp1 > 2\"]")
    ));
}

#[test]
fn shard_auto_with_an_array_of_more_than_2_64_tasks() {
    let err = Shard::from_slurm(|v| match v {
        "SLURM_ARRAY_TASK_ID" | "SLURM_ARRAY_TASK_MIN" => Some("0".into()),
        "SLURM_ARRAY_TASK_MAX" => Some(u64::MAX.to_string()),
        _ => None,
    })
    .unwrap_err();
    insta::assert_snapshot!(err.to_string());
}

#[test]
fn family_parameters_that_overflow_the_realised_model() {
    // w0^2 overflows: the job ran as an invalid_input row "matrix A has a non-finite entry".
    insta::assert_snapshot!(error(&replace(
        "kind = \"continuous\"\nA = [[-2, 3], [0, 1]]\nB = [[1], [0]]\nC = [[2, 0]]\nD = [[1]]",
        "kind = \"second-order\"\nkappa = 1\nw0 = [2, 1e200]\ndelta = 0.5"
    )));
}

/// BASE with its plant given by Markov parameters (`plant` replaces the continuous model).
fn markov(plant: &str) -> String {
    replace(
        "kind = \"continuous\"\nA = [[-2, 3], [0, 1]]\nB = [[1], [0]]\nC = [[2, 0]]\nD = [[1]]",
        plant,
    )
}

#[test]
fn markov_plant_inline_is_valid_and_stateless() {
    let text = markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5, 0.25]\nsamples = 3");
    let s = Study::from_toml(&text, Path::new("m.toml"), Path::new(".")).unwrap();
    let p = &s.plants[0];
    assert_eq!(p.kind, ilc_study::PlantKind::Markov);
    assert_eq!(
        (p.base.outputs(), p.base.inputs(), p.base.states()),
        (1, 1, 0)
    );
    assert!(p.x0.is_empty() && p.base.state_space().is_none());
    // Its own dt wins over [sampling] dt; samples = 3 on the plant overrides the horizon.
    let job = s.jobs().next().unwrap();
    assert_eq!((job.sampling.dt, job.sampling.n_samples), (0.01, 3));
}

#[test]
fn markov_plant_errors() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("h3.csv"), "0.1,0.2,0.3\n0.4,0.5,0.6\n").unwrap();
    std::fs::write(
        dir.path().join("ht.csv"),
        "t,h\n0,1.0\n0.01,0.5\n0.03,0.25\n",
    )
    .unwrap();
    let cases: Vec<(&str, String)> = vec![
        ("no parameters", markov("kind = \"markov\"\ndt = 0.01")),
        (
            "both inline and file",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\npath = \"h.csv\""),
        ),
        ("no dt", markov("kind = \"markov\"\nmarkov = [1.0, 0.5]")),
        (
            "a grid of dt",
            markov("kind = \"markov\"\ndt = [0.01, 0.02]\nmarkov = [1.0, 0.5]"),
        ),
        (
            "too few for the horizon (N = 201)",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5, 0.25]"),
        ),
        (
            "one parameter",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0]\nsamples = 2"),
        ),
        (
            "all zero",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [0.0, 0.0]\nsamples = 2"),
        ),
        (
            "not finite",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, nan]\nsamples = 2"),
        ),
        (
            "x0 and scale",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\nsamples = 2\nx0 = [0.0]\nscale = { matrix = \"B\", by = [1, 2] }"),
        ),
        (
            "a scale that overflows",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 1e300]\nsamples = 2\nscale = { matrix = \"H\", by = [1, 1e10] }"),
        ),
        (
            "state-space keys",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\nsamples = 2\nA = [[1]]"),
        ),
        (
            "inline with two inputs",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\nsamples = 2\ninputs = 2"),
        ),
        (
            "zero inputs",
            markov("kind = \"markov\"\ndt = 0.01\npath = \"h3.csv\"\nsamples = 2\ninputs = 0"),
        ),
        (
            "columns not a multiple of inputs",
            markov("kind = \"markov\"\ndt = 0.01\npath = \"h3.csv\"\nsamples = 2\ninputs = 2"),
        ),
        (
            "time column off the grid",
            markov("kind = \"markov\"\ndt = 0.01\npath = \"ht.csv\"\nsamples = 3"),
        ),
        (
            "missing file",
            markov("kind = \"markov\"\ndt = 0.01\npath = \"nowhere.npy\"\nsamples = 2"),
        ),
        (
            "markov keys on a continuous plant",
            replace("D = [[1]]", "D = [[1]]\nmarkov = [1.0, 0.5]"),
        ),
        (
            "the state-space kernel",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\nsamples = 2")
                .replace("name = \"base\"", "name = \"base\"\nkernel = \"state-space\""),
        ),
        (
            "an initial-state error",
            markov("kind = \"markov\"\ndt = 0.01\nmarkov = [1.0, 0.5]\nsamples = 2")
                + "\n[perturbation]\nseed = 1\nx0_sigma = 0.1\n",
        ),
    ];
    let mut all = String::new();
    for (what, text) in &cases {
        all.push_str(&format!("## {what}\n{}\n\n", error_in(text, dir.path())));
    }
    insta::assert_snapshot!(all);
}
