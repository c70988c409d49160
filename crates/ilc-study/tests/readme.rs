//! The complete example of studies/README.md is a valid study, and the numbers the README
//! states about it are the planner's.

use std::path::Path;

use ilc_study::{PlantKind, Record, Study};

fn readme() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies/README.md"))
        .unwrap()
}

fn complete_example(text: &str) -> String {
    let section = text.split("## A complete example").nth(1).expect("section");
    let start = section.find("```toml\n").expect("toml block") + "```toml\n".len();
    let end = section[start..].find("```").expect("end of block");
    section[start..start + end].to_owned()
}

#[test]
fn the_complete_example_is_valid_and_its_stated_counts_hold() {
    let text = readme();
    let toml = complete_example(&text);
    let s = Study::from_toml(&toml, Path::new("README.md"), Path::new("."))
        .unwrap_or_else(|e| panic!("{e}"));
    let kinds: Vec<PlantKind> = s.plants.iter().map(|p| p.kind).collect();
    assert_eq!(
        kinds,
        vec![
            PlantKind::Continuous,
            PlantKind::Discrete,
            PlantKind::SecondOrder,
            PlantKind::TransferFunction
        ]
    );
    assert_eq!(s.plant_cases(), Some(11));
    assert_eq!(s.law_points(), Some(15));
    let n = s.job_count().unwrap();
    assert_eq!(n, 11 * 2 * 15 * 3);
    assert_eq!(s.jobs().count() as u64, n);
    assert!(
        text.contains(&format!("= {n} jobs")),
        "README must state the job count {n}"
    );
    assert_eq!(s.output.record, Record::Signals);
    // the discrete soft arm keeps its own step and horizon: N = 1 / 0.02 + 1
    let arm = s.jobs().find(|j| &*j.plant.name == "soft-arm").unwrap();
    assert_eq!((arm.sampling.dt, arm.sampling.n_samples), (0.02, 51));
}
