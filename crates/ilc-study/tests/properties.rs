//! Property tests: planning is deterministic, keys are unique, keys do not depend on how the
//! TOML is ordered, shards partition the plan, and no input makes loading panic.

use std::collections::HashSet;
use std::path::Path;

use ilc_study::{JobKey, Shard, Study};
use proptest::prelude::*;

#[derive(Debug, Clone)]
enum GainSpec {
    Scalar(f64),
    List(Vec<f64>),
    Linspace(f64, f64, u32),
}

impl GainSpec {
    fn toml(&self) -> String {
        match self {
            GainSpec::Scalar(v) => format!("{v:?}"),
            GainSpec::List(v) => format!(
                "[{}]",
                v.iter()
                    .map(|x| format!("{x:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            GainSpec::Linspace(a, b, n) => format!("{{ linspace = [{a:?}, {b:?}, {n}] }}"),
        }
    }
    fn min(&self) -> f64 {
        match self {
            GainSpec::Scalar(v) => *v,
            GainSpec::List(v) => v.iter().copied().fold(f64::INFINITY, f64::min),
            GainSpec::Linspace(a, _, _) => *a,
        }
    }
}

#[derive(Debug, Clone)]
struct GLaw {
    kind: &'static str,
    gains: Vec<(&'static str, GainSpec)>,
    zip: bool,
    constraint: bool,
}

#[derive(Debug, Clone)]
struct Gen {
    plants: Vec<u8>, // 0: continuous, 1: second-order family, 2: discrete
    refs: Vec<u8>,   // 0: sine, 1: ramp, 2: piecewise
    laws: Vec<GLaw>,
    replicates: u32,
    dt_grid: bool,
}

/// One TOML table: its header and its key = value lines.
#[derive(Debug, Clone)]
struct Block {
    header: String,
    array: Option<&'static str>,
    keys: Vec<(String, String)>,
}

fn gain_spec() -> impl Strategy<Value = GainSpec> {
    prop_oneof![
        (1u32..20).prop_map(|v| GainSpec::Scalar(f64::from(v) * 0.05)),
        prop::collection::btree_set(1u32..40, 1..4)
            .prop_map(|s| GainSpec::List(s.into_iter().map(|v| f64::from(v) * 0.025).collect())),
        (1u32..10, 1u32..10, 2u32..5).prop_map(|(a, w, n)| GainSpec::Linspace(
            f64::from(a) * 0.1,
            f64::from(a + w) * 0.1,
            n
        )),
    ]
}

fn law() -> impl Strategy<Value = GLaw> {
    let kinds: [(&'static str, &'static [&'static str]); 4] = [
        ("fast", &["lp1", "ld1", "lp2", "ld2"]),
        ("open-loop-difference", &["lp1", "ld1"]),
        ("p-type", &["lp1"]),
        ("pd-type", &["lp", "ld"]),
    ];
    (
        0usize..4,
        prop::collection::vec(gain_spec(), 4),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(move |(k, specs, zip, constraint)| {
            let (kind, names) = kinds[k];
            let mut gains: Vec<(&'static str, GainSpec)> =
                names.iter().copied().zip(specs).collect();
            let zip = zip && gains.len() >= 2;
            if zip {
                // zipped gains need equal lengths: make the second a shifted copy of the first
                let first: Vec<f64> = match &gains[0].1 {
                    GainSpec::List(v) => v.clone(),
                    GainSpec::Scalar(v) => vec![*v],
                    GainSpec::Linspace(a, b, n) => (0..*n)
                        .map(|i| a + (b - a) * f64::from(i) / f64::from(n - 1))
                        .collect(),
                };
                gains[0].1 = GainSpec::List(first.clone());
                gains[1].1 = GainSpec::List(first.iter().map(|v| v + 0.01).collect());
            }
            GLaw {
                kind,
                gains,
                zip,
                constraint,
            }
        })
}

fn gen() -> impl Strategy<Value = Gen> {
    (
        prop::collection::vec(0u8..3, 1..4),
        prop::collection::vec(0u8..3, 1..4),
        prop::collection::vec(law(), 1..4),
        1u32..3,
        any::<bool>(),
    )
        .prop_map(|(plants, refs, laws, replicates, dt_grid)| {
            // one entry per law kind (two entries of one law with overlapping grids are refused)
            let mut seen = HashSet::new();
            let laws = laws.into_iter().filter(|l| seen.insert(l.kind)).collect();
            Gen {
                plants,
                refs,
                laws,
                replicates,
                dt_grid,
            }
        })
}

fn kv(k: &str, v: impl Into<String>) -> (String, String) {
    (k.to_owned(), v.into())
}

fn blocks(g: &Gen) -> Vec<Block> {
    let mut out = vec![
        Block {
            header: "[study]".into(),
            array: None,
            keys: vec![kv("name", "\"prop\""), kv("seed", "11")],
        },
        Block {
            header: "[sampling]".into(),
            array: None,
            keys: vec![
                kv("dt", if g.dt_grid { "[0.01, 0.02]" } else { "0.01" }),
                kv("horizon", "0.2"),
            ],
        },
        Block {
            header: "[run]".into(),
            array: None,
            keys: vec![
                kv("max_trials", "5"),
                kv("tolerance", "1e-6"),
                kv("norms", "[1, 2, \"inf\"]"),
                kv("lead", "\"auto\""),
            ],
        },
    ];
    if g.replicates > 1 {
        out.push(Block {
            header: "[perturbation]".into(),
            array: None,
            keys: vec![
                kv("noise_sigma", "0.001"),
                kv("x0_sigma", "0.01"),
                kv("replicates", g.replicates.to_string()),
            ],
        });
    }
    for (i, p) in g.plants.iter().enumerate() {
        let i1 = i as f64 + 1.0;
        let keys = match p {
            0 => vec![
                kv("name", format!("\"p{i}\"")),
                kv("kind", "\"continuous\""),
                kv("A", format!("[[{:?}, 1], [0, -1]]", -i1)),
                kv("B", "[[0], [1]]"),
                kv("C", "[[1, 0]]"),
                kv("D", "[[0.5]]"),
            ],
            1 => vec![
                kv("name", format!("\"p{i}\"")),
                kv("kind", "\"second-order\""),
                kv("kappa", "[1, 2]"),
                kv("w0", format!("{:?}", 10.0 + i1)),
                kv("delta", "0.3"),
            ],
            _ => vec![
                kv("name", format!("\"p{i}\"")),
                kv("kind", "\"discrete\""),
                kv("Ad", format!("[[0.9, {:?}], [0, 0.8]]", 0.1 * i1)),
                kv("Bd", "[[0.1], [1]]"),
                kv("C", "[[1, 0]]"),
                kv("D", "0"),
                kv("dt", "0.02"),
            ],
        };
        out.push(Block {
            header: "[[plants]]".into(),
            array: Some("plants"),
            keys,
        });
    }
    for (j, r) in g.refs.iter().enumerate() {
        let j1 = j as f64 + 1.0;
        let keys = match r {
            0 => vec![
                kv("name", format!("\"r{j}\"")),
                kv("kind", "\"sine\""),
                kv("amplitude", format!("\"{:?} deg\"", 10.0 * j1)),
                kv("frequency", "\"1 Hz\""),
                kv("phase", "0.1"),
            ],
            1 => vec![
                kv("name", format!("\"r{j}\"")),
                kv("kind", "\"ramp\""),
                kv("slope", format!("{j1:?}")),
                kv("offset", "0.5"),
            ],
            _ => vec![
                kv("name", format!("\"r{j}\"")),
                kv("kind", "\"piecewise-constant\""),
                kv("breakpoints", "[0.1]"),
                kv("values", format!("[0, {j1:?}]")),
            ],
        };
        out.push(Block {
            header: "[[references]]".into(),
            array: Some("references"),
            keys,
        });
    }
    for l in &g.laws {
        let gains: Vec<String> = l
            .gains
            .iter()
            .map(|(n, s)| format!("{n} = {}", s.toml()))
            .collect();
        let mut keys = vec![
            kv("law", format!("\"{}\"", l.kind)),
            kv("gains", format!("{{ {} }}", gains.join(", "))),
        ];
        if l.zip {
            keys.push(kv(
                "zip",
                format!("[[\"{}\", \"{}\"]]", l.gains[0].0, l.gains[1].0),
            ));
        }
        if l.constraint {
            let (n, s) = &l.gains[0];
            keys.push(kv(
                "constraints",
                format!("[\"{n} <= 0.5 or {n} == {:?}\"]", s.min()),
            ));
        }
        out.push(Block {
            header: "[[laws]]".into(),
            array: Some("laws"),
            keys,
        });
    }
    out
}

/// A small deterministic shuffle (xorshift), so failures reproduce from the seed.
fn shuffle<T>(v: &mut [T], seed: &mut u64) {
    for i in (1..v.len()).rev() {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        let j = (*seed % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

/// Renders blocks; with a seed, shuffles keys within tables and the order of tables. With
/// `keep_arrays`, entries of one array keep their relative order (so plan order is kept).
fn render(blocks: &[Block], seed: Option<u64>, keep_arrays: bool) -> String {
    let mut bs: Vec<Block> = blocks.to_vec();
    if let Some(mut s) = seed {
        let mut s0 = s | 1;
        for b in &mut bs {
            shuffle(&mut b.keys, &mut s0);
        }
        s |= 1;
        shuffle(&mut bs, &mut s);
        if keep_arrays {
            for name in ["plants", "references", "laws"] {
                let orig: Vec<Block> = blocks
                    .iter()
                    .filter(|b| b.array == Some(name))
                    .cloned()
                    .collect();
                let mut it = orig.into_iter();
                for b in bs.iter_mut().filter(|b| b.array == Some(name)) {
                    let mut o = it.next().expect("same count");
                    let mut s1 = s0;
                    shuffle(&mut o.keys, &mut s1);
                    *b = o;
                }
            }
        }
    }
    bs.iter()
        .map(|b| {
            let body: Vec<String> = b.keys.iter().map(|(k, v)| format!("{k} = {v}")).collect();
            format!("{}\n{}\n", b.header, body.join("\n"))
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn load(text: &str) -> Study {
    Study::from_toml(text, Path::new("prop.toml"), Path::new("."))
        .unwrap_or_else(|e| panic!("{e}\n---\n{text}"))
}

fn keys(s: &Study) -> Vec<JobKey> {
    s.jobs().map(|j| j.key).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    #[test]
    fn count_matches_iteration_and_keys_are_unique(g in gen()) {
        let s = load(&render(&blocks(&g), None, true));
        let ks = keys(&s);
        prop_assert_eq!(s.job_count().unwrap(), ks.len() as u64);
        let set: HashSet<_> = ks.iter().copied().collect();
        prop_assert_eq!(set.len(), ks.len());
        let idx: Vec<u64> = s.jobs().map(|j| j.index).collect();
        prop_assert_eq!(idx, (0..ks.len() as u64).collect::<Vec<_>>());
    }

    #[test]
    fn planning_is_deterministic(g in gen()) {
        let text = render(&blocks(&g), None, true);
        let a: Vec<(JobKey, u64, u64)> = load(&text).jobs().map(|j| (j.key, j.index, j.seed)).collect();
        let b: Vec<(JobKey, u64, u64)> = load(&text).jobs().map(|j| (j.key, j.index, j.seed)).collect();
        prop_assert_eq!(a, b);
    }

    #[test]
    fn reordering_keys_and_tables_keeps_keys(g in gen(), seed in any::<u64>()) {
        let bs = blocks(&g);
        let base = keys(&load(&render(&bs, None, true)));
        // keys and tables shuffled, array entries in order: the same plan, job by job
        let same = keys(&load(&render(&bs, Some(seed), true)));
        prop_assert_eq!(&same, &base);
        // array entries shuffled too: the same set of jobs
        let moved: HashSet<JobKey> = keys(&load(&render(&bs, Some(seed), false))).into_iter().collect();
        prop_assert_eq!(moved, base.into_iter().collect::<HashSet<_>>());
    }

    #[test]
    fn shards_are_disjoint_and_cover_the_plan(g in gen(), n in 1u64..9) {
        let s = load(&render(&blocks(&g), None, true));
        let all: HashSet<JobKey> = keys(&s).into_iter().collect();
        let mut union = HashSet::new();
        let mut total = 0usize;
        for i in 0..n {
            for j in s.jobs_in(Shard::new(i, n).unwrap()) {
                union.insert(j.key);
                total += 1;
            }
        }
        prop_assert_eq!(total, all.len());
        prop_assert_eq!(union, all);
    }
}

const VALID: &str = include_str!("../../../studies/examples/minimal.toml");

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

    #[test]
    fn edited_studies_never_panic(edits in prop::collection::vec((0usize..2000, 0usize..8, "[\\[\\]{}=,.\"'a-z0-9 \\n#-]{0,6}"), 1..4)) {
        let mut text = VALID.to_owned();
        for (at, del, ins) in edits {
            let mut at = at.min(text.len());
            while !text.is_char_boundary(at) { at -= 1; }
            let mut end = (at + del).min(text.len());
            while !text.is_char_boundary(end) { end -= 1; }
            text.replace_range(at..end, &ins);
        }
        let _ = Study::from_toml(&text, Path::new("fuzz.toml"), Path::new("."));
    }

    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,200}") {
        let _ = Study::from_toml(&text, Path::new("fuzz.toml"), Path::new("."));
    }

    #[test]
    fn numbers_swapped_for_extremes_never_panic(pick in 0usize..64, value in prop_oneof![
        Just("nan".to_owned()), Just("inf".to_owned()), Just("-inf".to_owned()), Just("0".to_owned()),
        Just("-1".to_owned()), Just("1e308".to_owned()), Just("9223372036854775807".to_owned()),
        Just("-9223372036854775808".to_owned()), Just("[]".to_owned()), Just("{}".to_owned()), Just("\"x\"".to_owned()),
        Just("{ linspace = [0, 1, 1e18] }".to_owned()), Just("{ uniform = [0, 1], n = 0 }".to_owned()),
        Just("{ range = [0, 1e300, 1e-300] }".to_owned()), Just("[[]]".to_owned()),
    ]) {
        // replace the pick-th number in the file
        let mut spans = Vec::new();
        let b = VALID.as_bytes();
        let mut i = 0;
        while i < b.len() {
            if b[i].is_ascii_digit() && (i == 0 || !b[i - 1].is_ascii_alphanumeric()) {
                let s = i;
                while i < b.len() && (b[i].is_ascii_digit() || b[i] == b'.' || b[i] == b'e' || b[i] == b'-') { i += 1; }
                spans.push(s..i);
            } else {
                i += 1;
            }
        }
        let span = spans[pick % spans.len()].clone();
        let mut text = VALID.to_owned();
        text.replace_range(span, &value);
        let _ = Study::from_toml(&text, Path::new("fuzz.toml"), Path::new("."));
    }
}
