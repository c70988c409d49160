//! Raw spec → resolved [`Study`]: every check that needs more than a type, with field paths.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::constraint::Constraint;
use crate::error::Diagnostic;
use crate::grid::{resolve_grid, Domain, Grid, GridContext};
use crate::key::{plant_digest, reference_digest, run_digest};
use crate::law::{GainAxis, GainName, LawKind, LawSpec, CONSTRAINT_VARS};
use crate::path::FieldPath;
use crate::plant::{
    samples_for, second_order, transfer_function, FamilyAxis, Length, MarkovModel, Matrix,
    MatrixName, PlantKind, PlantModel, PlantPoint, PlantSpec, StateSpace,
};
use crate::raw::*;
use crate::reference::{deg, Reference, Signal, SineTerm};
use crate::settings::{
    E0Convention, InitialInput, Kernel, Lead, OutputSettings, PNorm, Perturbation, Record,
    RunSettings,
};
use crate::study::Study;

/// The matrices a state-space plant's `scale` can name, in the order of their names.
const STATE_SPACE_MATRICES: [MatrixName; 4] =
    [MatrixName::A, MatrixName::B, MatrixName::C, MatrixName::D];

/// Enumeration cap for checks that walk a grid (duplicate detection, empty-after-constraints).
const CHECK_CAP: u64 = 1_000_000;

struct V<'a> {
    errs: Vec<Diagnostic>,
    base_dir: &'a Path,
    grid_ctx: GridContext,
}

impl V<'_> {
    fn err(&mut self, path: &FieldPath, msg: impl Into<String>) {
        self.errs.push(Diagnostic::at(path, msg));
    }
    /// Resolves a grid; `stream` names its random stream (see [`GridContext::stream`]).
    fn grid_in(
        &mut self,
        raw: &RawGrid,
        path: &FieldPath,
        domain: Domain,
        stream: String,
    ) -> Option<Grid> {
        self.grid_ctx.stream = stream;
        resolve_grid(raw, path, domain, &self.grid_ctx, &mut self.errs)
    }
    /// Resolves a grid whose path is stable under reordering (top-level tables only).
    fn grid(&mut self, raw: &RawGrid, path: &FieldPath, domain: Domain) -> Option<Grid> {
        self.grid_ctx.stream = path.to_string();
        resolve_grid(raw, path, domain, &self.grid_ctx, &mut self.errs)
    }
    fn finite(&mut self, path: &FieldPath, v: f64) -> f64 {
        if !v.is_finite() {
            self.err(path, format!("must be a finite number, got {v}"));
        }
        crate::grid::normalise_zero(v)
    }
    fn finite_list(&mut self, path: &FieldPath, v: &[f64]) -> Vec<f64> {
        v.iter()
            .enumerate()
            .map(|(i, x)| self.finite(&path.index(i), *x))
            .collect()
    }
    /// Flags keys that are present but belong to another kind.
    fn foreign(&mut self, base: &FieldPath, present: &[(&str, bool)], owner: &str, allowed: &str) {
        for (k, here) in present {
            if *here {
                self.err(
                    &base.key(k),
                    format!("`{k}` does not belong to {owner}; it takes {allowed}"),
                );
            }
        }
    }
}

/// Validates a raw study. `file` names the study in messages; `base_dir` anchors data paths.
pub(crate) fn validate(
    raw: RawStudy,
    file: &Path,
    base_dir: &Path,
) -> Result<Study, Vec<Diagnostic>> {
    let root = FieldPath::root();
    let header = raw.study.unwrap_or_default();
    let mut v = V {
        errs: Vec::new(),
        base_dir,
        grid_ctx: GridContext {
            study_seed: header.seed,
            stream: String::new(),
        },
    };

    // [study]
    let hp = root.key("study");
    let name = match header.name {
        Some(n)
            if !n.is_empty()
                && n.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "._-".contains(c))
                && n != "."
                && n != ".." =>
        {
            n
        }
        Some(n) => {
            v.err(
                &hp.key("name"),
                format!("`{n}` is not usable as a folder name: use letters, digits, `.`, `_`, `-`"),
            );
            String::new()
        }
        None => {
            v.err(&hp, "every study needs a name: add `[study]` with `name = \"...\"` (it names the output folder results/<name>/)");
            String::new()
        }
    };
    let kernel = match header.kernel {
        None | Some(KernelName::Auto) => Kernel::Auto,
        Some(KernelName::Dense) => Kernel::Dense,
        Some(KernelName::StateSpace) => Kernel::StateSpace,
        Some(KernelName::Fft) => Kernel::Fft,
    };

    // [sampling]
    let sp = root.key("sampling");
    let sampling = raw.sampling.unwrap_or_default();
    let g_dt = sampling
        .dt
        .as_ref()
        .and_then(|g| v.grid(g, &sp.key("dt"), Domain::Positive));
    let g_len = resolve_length(&mut v, &sampling, &sp, "sampling");

    // [[plants]]
    let plants = resolve_plants(
        &mut v,
        raw.plants,
        g_dt.as_ref(),
        g_len.as_ref(),
        &root.key("plants"),
        &sp,
    );

    // [[references]]
    let references = resolve_references(&mut v, raw.references, &root.key("references"));

    // [[laws]]
    let laws = resolve_laws(&mut v, raw.laws, &root.key("laws"));

    // [run], [perturbation], [output]
    let run = resolve_run(
        &mut v,
        raw.run.unwrap_or_default(),
        &root.key("run"),
        &plants,
    );
    let perturbation = resolve_perturbation(
        &mut v,
        raw.perturbation.unwrap_or_default(),
        header.seed,
        &root.key("perturbation"),
    );
    let output = resolve_output(
        &mut v,
        raw.output.unwrap_or_default(),
        &name,
        run.max_trials,
        &root.key("output"),
    );

    cross_check(&mut v, &plants, &references, &laws);
    if let Some((i, p)) = plants
        .iter()
        .enumerate()
        .find(|(_, (p, _))| p.kind == PlantKind::Markov)
        .map(|(i, (p, _))| (i, p))
    {
        if kernel == Kernel::StateSpace {
            v.err(
                &hp.key("kernel"),
                format!("plants[{i}] (`{}`) is given by its Markov parameters only, so it has no state-space model for the state-space kernel; use \"auto\", \"dense\" or \"fft\"", p.name),
            );
        }
        if perturbation.x0_sigma > 0.0 {
            v.err(
                &root.key("perturbation").key("x0_sigma"),
                format!("plants[{i}] (`{}`) is a markov plant with no state, so an initial-state error does not apply to it; set x0_sigma = 0, or run the markov plant in a study of its own", p.name),
            );
        }
    }

    if !v.errs.is_empty() {
        return Err(v.errs);
    }
    let references: Vec<Arc<Reference>> = references.into_iter().map(Arc::new).collect();
    let reference_digests = references.iter().map(|r| reference_digest(r)).collect();
    let run_d = run_digest(&run);
    Ok(Study {
        name,
        description: header.description,
        file: file.to_path_buf(),
        seed: header.seed,
        kernel,
        plants: plants.into_iter().map(|(p, _)| p).collect(),
        references,
        laws,
        run: Arc::new(run),
        perturbation: Arc::new(perturbation),
        output,
        reference_digests,
        run_digest: run_d,
    })
}

/// Where a plant's sampling came from, for messages.
struct SamplingOrigin {
    length: FieldPath,
}

fn resolve_length(v: &mut V<'_>, s: &RawSampling, at: &FieldPath, stream: &str) -> Option<Length> {
    match (&s.horizon, &s.samples) {
        (Some(_), Some(_)) => {
            v.err(
                &at.key("samples"),
                "give `horizon` (seconds) or `samples` (N), not both",
            );
            None
        }
        (Some(h), None) => v
            .grid_in(
                h,
                &at.key("horizon"),
                Domain::Positive,
                format!("{stream}:horizon"),
            )
            .map(Length::Horizon),
        (None, Some(n)) => v
            .grid_in(
                n,
                &at.key("samples"),
                Domain::Count,
                format!("{stream}:samples"),
            )
            .map(Length::Samples),
        (None, None) => None,
    }
}

fn matrix(v: &mut V<'_>, raw: &RawMatrix, path: &FieldPath, name: &str) -> Option<Matrix> {
    let rows = &raw.0;
    if rows.is_empty() || rows[0].is_empty() {
        v.err(
            path,
            format!("{name} is empty; write it as a list of rows, e.g. [[1, 0], [0, 1]]"),
        );
        return None;
    }
    let cols = rows[0].len();
    let mut ok = true;
    for (i, r) in rows.iter().enumerate() {
        if r.len() != cols {
            v.err(
                &path.index(i),
                format!(
                    "row {i} of {name} has {} entries but row 0 has {cols}",
                    r.len()
                ),
            );
            ok = false;
        }
        for (j, x) in r.iter().enumerate() {
            if !x.is_finite() {
                v.err(
                    &path.index(i).index(j),
                    format!("must be a finite number, got {x}"),
                );
                ok = false;
            }
        }
    }
    ok.then(|| Matrix {
        rows: rows.len(),
        cols,
        data: rows
            .iter()
            .flatten()
            .map(|x| crate::grid::normalise_zero(*x))
            .collect(),
    })
}

/// Checks the shapes of A (n x n), B (n x r), C (m x n), D (m x r).
fn state_space(
    v: &mut V<'_>,
    at: &FieldPath,
    names: [&str; 4],
    raws: [&Option<RawMatrix>; 4],
) -> Option<StateSpace> {
    let mut ms = Vec::new();
    for (n, r) in names.iter().zip(raws) {
        match r {
            Some(r) => ms.push(matrix(v, r, &at.key(n), n)),
            None => {
                v.err(
                    at,
                    format!("missing `{n}`: this plant takes {}", names.join(", ")),
                );
                ms.push(None);
            }
        }
    }
    let [a, b, c, d]: [Option<Matrix>; 4] = ms.try_into().ok()?;
    let (a, b, c, d) = (a?, b?, c?, d?);
    let [na, nb, nc, nd] = names;
    let n = a.rows;
    let mut ok = true;
    if a.cols != n {
        v.err(
            &at.key(na),
            format!("{na} must be square (n x n), got {} x {}", a.rows, a.cols),
        );
        // the other shapes are judged against n, which is unknown now
        return None;
    }
    if b.rows != n {
        v.err(
            &at.key(nb),
            format!(
                "{nb} must have n = {n} rows (one per state, like {na}), got {} x {}",
                b.rows, b.cols
            ),
        );
        ok = false;
    }
    if c.cols != n {
        v.err(
            &at.key(nc),
            format!(
                "{nc} must have n = {n} columns (one per state, like {na}), got {} x {}",
                c.rows, c.cols
            ),
        );
        ok = false;
    }
    if d.rows != c.rows || d.cols != b.cols {
        v.err(
            &at.key(nd),
            format!(
                "{nd} must be m x r = {} x {} (outputs of {nc} by inputs of {nb}), got {} x {}",
                c.rows, b.cols, d.rows, d.cols
            ),
        );
        ok = false;
    }
    ok.then_some(StateSpace { a, b, c, d })
}

type ResolvedPlant = (PlantSpec, SamplingOrigin);

fn resolve_plants(
    v: &mut V<'_>,
    raw: Option<Vec<RawPlant>>,
    g_dt: Option<&Grid>,
    g_len: Option<&Length>,
    at: &FieldPath,
    sp: &FieldPath,
) -> Vec<ResolvedPlant> {
    let raw = raw.unwrap_or_default();
    if raw.is_empty() {
        v.err(
            at,
            "a study needs at least one plant: add a [[plants]] table",
        );
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut names: HashMap<String, usize> = HashMap::new();
    for (i, p) in raw.into_iter().enumerate() {
        let pp = at.index(i);
        let name = match &p.name {
            Some(n) if !n.trim().is_empty() => {
                if let Some(j) = names.insert(n.clone(), i) {
                    v.err(
                        &pp.key("name"),
                        format!(
                            "duplicate plant name `{n}` (also plants[{j}]); names must be unique"
                        ),
                    );
                }
                n.clone()
            }
            _ => {
                v.err(&pp, "missing `name` (e.g. name = \"arm\")");
                format!("plants[{i}]")
            }
        };
        if let Some(r) = resolve_plant(v, p, name, &pp, g_dt, g_len, sp) {
            out.push(r);
        }
    }
    // Each family point is realised once (up to CHECK_CAP per plant) for two checks: a matrix
    // entry its parameters overflow (w0 = 1e200 squares to inf) cannot be discretised or
    // simulated, and, when the whole grid of cases fits CHECK_CAP, the same model and sampling
    // twice would give duplicate job keys.
    let total: u64 = out
        .iter()
        .map(|(p, _)| p.case_len().unwrap_or(u64::MAX))
        .fold(0, u64::saturating_add);
    // (model digest, dt bits, N) -> (plant, family point) of the first case seen.
    type Cases = HashMap<([u8; 32], u64, usize), (usize, u64)>;
    let mut seen: Option<Cases> = (total <= CHECK_CAP).then(HashMap::new);
    let mut duplicate = None;
    for (i, (p, _)) in out.iter().enumerate() {
        let ns = p.sampling_len().unwrap_or(0);
        let mut overflow_reported = false;
        for f in 0..p.family_len().unwrap_or(0).min(CHECK_CAP) {
            if overflow_reported && seen.is_none() {
                break;
            }
            let point = p.point(i, f);
            if !overflow_reported {
                if let Some(msg) = overflowing_entry(&point) {
                    v.err(&at.index(i), msg);
                    overflow_reported = true;
                }
            }
            let Some(keys) = seen.as_mut() else {
                continue;
            };
            let d = plant_digest(&point);
            for s in 0..ns {
                let smp = p.sampling(s);
                if let Some((j, _)) = keys.insert((d, smp.dt.to_bits(), smp.n_samples), (i, f)) {
                    let msg = if i == j {
                        "two points of this plant's grid give the same model and sampling; remove the repeated values".to_owned()
                    } else {
                        format!("has the same model and sampling as plants[{j}]; remove one (job keys would repeat)")
                    };
                    // Reported after the overflow checks, which go on; one duplicate is enough.
                    duplicate = Some((at.index(i), msg));
                    seen = None;
                    break;
                }
            }
        }
    }
    if let Some((path, msg)) = duplicate {
        v.err(&path, msg);
    }
    out
}

/// The first non-finite matrix entry of a realised family point, as a diagnostic.
fn overflowing_entry(point: &PlantPoint) -> Option<String> {
    let (names, matrices): (&[&str], Vec<&Matrix>) = match &point.model {
        PlantModel::Discrete { ss, .. } => {
            (&["Ad", "Bd", "C", "D"], vec![&ss.a, &ss.b, &ss.c, &ss.d])
        }
        PlantModel::Continuous(ss) => (&["A", "B", "C", "D"], vec![&ss.a, &ss.b, &ss.c, &ss.d]),
        // Finite as read, but a scale factor can overflow them (row j m + a is h_j's row a).
        PlantModel::Markov(mk) => (&["H"], vec![&*mk.blocks]),
    };
    names.iter().zip(matrices).find_map(|(name, m)| {
        let (r, c) = (0..m.rows)
            .flat_map(|r| (0..m.cols).map(move |c| (r, c)))
            .find(|&(r, c)| !m.get(r, c).is_finite())?;
        let which = if point.params.is_empty() {
            "the realised model".to_string()
        } else {
            let ps: Vec<String> = point
                .params
                .iter()
                .map(|(k, x)| format!("{k} = {x:?}"))
                .collect();
            format!("the model at {}", ps.join(", "))
        };
        Some(format!(
            "{which} has {name}[{r}][{c}] = {}: the parameters overflow; use smaller values",
            m.get(r, c)
        ))
    })
}

/// Every model key of a plant entry with whether it is present, in canonical order, minus the keys
/// `own` that its kind takes (what is left must be absent).
fn keys_not_of(p: &RawPlant, own: &[&str]) -> Vec<(&'static str, bool)> {
    [
        ("A", p.a.is_some()),
        ("B", p.b.is_some()),
        ("C", p.c.is_some()),
        ("D", p.d.is_some()),
        ("Ad", p.ad.is_some()),
        ("Bd", p.bd.is_some()),
        ("num", p.num.is_some()),
        ("den", p.den.is_some()),
        ("kappa", p.kappa.is_some()),
        ("w0", p.w0.is_some()),
        ("delta", p.delta.is_some()),
        ("markov", p.markov.is_some()),
        ("path", p.path.is_some()),
        ("inputs", p.inputs.is_some()),
    ]
    .into_iter()
    .filter(|(k, _)| !own.contains(k))
    .collect()
}

/// The single sampling step a discrete or Markov plant states as its own `dt`.
fn own_dt(
    v: &mut V<'_>,
    p: &RawPlant,
    pp: &FieldPath,
    name: &str,
    a: &str,
    model: &str,
) -> Option<f64> {
    match &p.dt {
        None => {
            v.err(
                pp,
                format!("missing `dt`: {a} states its own sampling step in seconds"),
            );
            None
        }
        Some(g) => match v.grid_in(
            g,
            &pp.key("dt"),
            Domain::Positive,
            format!("plant:{name}:dt"),
        ) {
            Some(g) if g.len() == 1 => Some(g.get(0)),
            Some(_) => {
                v.err(
                    &pp.key("dt"),
                    format!("{model} has one sampling step; give a single number"),
                );
                None
            }
            None => None,
        },
    }
}

/// The Markov parameters of a `kind = "markov"` plant, stacked (L m x r) with m: inline
/// `markov = [h_0, h_1, ...]` (SISO) or a `path` to a .csv or .npy file with one row per
/// sample j and m r columns, column a r + b holding entry (a, b) of h_j (`inputs = r`,
/// default 1). A CSV time column (`t` or `time`) must read j dt.
fn markov_blocks(
    v: &mut V<'_>,
    p: &RawPlant,
    pp: &FieldPath,
    dt: Option<f64>,
) -> Option<(Matrix, usize)> {
    let r = match p.inputs {
        Some(0) => {
            v.err(&pp.key("inputs"), "inputs must be at least 1");
            return None;
        }
        Some(r) => r as usize,
        None => 1,
    };
    let (columns, at) = match (&p.markov, &p.path) {
        (Some(_), Some(_)) => {
            v.err(pp, "give the Markov parameters either inline (`markov`) or from a file (`path`), not both");
            return None;
        }
        (None, None) => {
            v.err(pp, "missing `markov` or `path`: a markov plant needs its Markov parameters h_0 = D, h_1, ..., inline (markov = [0.0, 0.5, 0.25]) or from a .csv or .npy file (path = \"impulse.csv\")");
            return None;
        }
        (Some(h), None) => {
            let at = pp.key("markov");
            if p.inputs.is_some_and(|r| r != 1) {
                v.err(&pp.key("inputs"), "inline `markov` lists h_0, h_1, ... of a single-input single-output plant; for r inputs give a file (`path`) with m r columns");
                return None;
            }
            let before = v.errs.len();
            let h = v.finite_list(&at, h);
            if v.errs.len() != before {
                return None;
            }
            (vec![h], at)
        }
        (None, Some(file)) => {
            let at = pp.key("path");
            let full: PathBuf = v.base_dir.join(file);
            let npy = full
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
            let loaded = if npy {
                crate::data::load_npy(&full, file)
            } else {
                crate::data::load_csv(&full, file)
            };
            let loaded = match loaded {
                Ok(l) => l,
                Err(e) => {
                    v.err(&at, e);
                    return None;
                }
            };
            if let (Some(time), Some(dt)) = (&loaded.time, dt) {
                if let Some((j, t)) = time
                    .iter()
                    .enumerate()
                    .find(|&(j, t)| (t - j as f64 * dt).abs() > 1e-9 * dt.max(t.abs()))
                {
                    v.err(&at, format!("{file}: the time column reads {t} at row {j}, but h_{j} is sampled at {j} dt = {} s; the rows must be h_0, h_1, ... at t = 0, dt, 2 dt, ...", j as f64 * dt));
                    return None;
                }
            }
            if loaded.columns.len() % r != 0 {
                v.err(&at, format!("{file} has {} column(s), which is not m r for inputs = {r}: give one column per (output, input) pair, output-major", loaded.columns.len()));
                return None;
            }
            (loaded.columns, at)
        }
    };
    let m = columns.len() / r;
    let len = columns[0].len();
    if len < 2 {
        v.err(&at, format!("{len} Markov parameter(s): a trial needs at least 2 samples, so give at least h_0 and h_1"));
        return None;
    }
    if columns.iter().flatten().all(|x| *x == 0.0) {
        v.err(
            &at,
            "every Markov parameter is zero: the input does not reach the output",
        );
        return None;
    }
    let mut blocks = Matrix::zeros(len * m, r);
    for (k, col) in columns.iter().enumerate() {
        let (a, b) = (k / r, k % r);
        for (j, x) in col.iter().enumerate() {
            blocks.set(j * m + a, b, crate::grid::normalise_zero(*x));
        }
    }
    Some((blocks, m))
}

fn resolve_plant(
    v: &mut V<'_>,
    p: RawPlant,
    name: String,
    pp: &FieldPath,
    g_dt: Option<&Grid>,
    g_len: Option<&Length>,
    sp: &FieldPath,
) -> Option<ResolvedPlant> {
    let Some(kind) = p.kind else {
        v.err(pp, "missing `kind`: one of \"continuous\", \"discrete\", \"transfer-function\", \"second-order\", \"markov\"");
        return None;
    };
    let ct = "A, B, C, D";
    let mut axes = Vec::new();
    let (kind, base): (PlantKind, Option<PlantModel>) = match kind {
        PlantKindName::Continuous => {
            v.foreign(
                pp,
                &keys_not_of(&p, &["A", "B", "C", "D"]),
                "a continuous plant",
                ct,
            );
            let ss = state_space(v, pp, ["A", "B", "C", "D"], [&p.a, &p.b, &p.c, &p.d]);
            (PlantKind::Continuous, ss.map(PlantModel::Continuous))
        }
        PlantKindName::Discrete => {
            v.foreign(
                pp,
                &keys_not_of(&p, &["C", "D", "Ad", "Bd"]),
                "a discrete plant",
                "Ad, Bd, C, D, dt",
            );
            let ss = state_space(v, pp, ["Ad", "Bd", "C", "D"], [&p.ad, &p.bd, &p.c, &p.d]);
            let dt = own_dt(v, &p, pp, &name, "a discrete plant", "a discrete model");
            match (ss, dt) {
                (Some(ss), Some(dt)) => {
                    (PlantKind::Discrete, Some(PlantModel::Discrete { ss, dt }))
                }
                _ => (PlantKind::Discrete, None),
            }
        }
        PlantKindName::TransferFunction => {
            v.foreign(
                pp,
                &keys_not_of(&p, &["num", "den"]),
                "a transfer-function plant",
                "num, den (descending powers of s)",
            );
            let num = p.num.as_ref().map(|n| v.finite_list(&pp.key("num"), n));
            let den = p.den.as_ref().map(|d| v.finite_list(&pp.key("den"), d));
            match (num, den) {
                (Some(num), Some(den)) => {
                    let num: Vec<f64> = num.iter().copied().skip_while(|x| *x == 0.0).collect();
                    let den: Vec<f64> = den.iter().copied().skip_while(|x| *x == 0.0).collect();
                    if den.len() < 2 {
                        v.err(&pp.key("den"), "den needs degree >= 1 (at least two coefficients, leading one non-zero), e.g. [1, 2, 1] for s^2 + 2 s + 1");
                        (PlantKind::TransferFunction, None)
                    } else if num.is_empty() {
                        v.err(
                            &pp.key("num"),
                            "num is zero: the plant would have no effect",
                        );
                        (PlantKind::TransferFunction, None)
                    } else if num.len() > den.len() {
                        v.err(
                            &pp.key("num"),
                            format!(
                                "improper transfer function: num has degree {} but den only {}; the plant must be proper",
                                num.len() - 1,
                                den.len() - 1
                            ),
                        );
                        (PlantKind::TransferFunction, None)
                    } else {
                        match transfer_function(&num, &den) {
                            Ok(ss) => (
                                PlantKind::TransferFunction,
                                Some(PlantModel::Continuous(ss)),
                            ),
                            Err(e) => {
                                v.err(pp, format!("cannot realise num/den: {e}"));
                                (PlantKind::TransferFunction, None)
                            }
                        }
                    }
                }
                (n, d) => {
                    if n.is_none() {
                        v.err(
                            pp,
                            "missing `num` (numerator coefficients, descending powers of s)",
                        );
                    }
                    if d.is_none() {
                        v.err(
                            pp,
                            "missing `den` (denominator coefficients, descending powers of s)",
                        );
                    }
                    (PlantKind::TransferFunction, None)
                }
            }
        }
        PlantKindName::SecondOrder => {
            v.foreign(
                pp,
                &keys_not_of(&p, &["kappa", "w0", "delta"]),
                "a second-order plant",
                "kappa, w0, delta (each a number or a grid)",
            );
            let mut vals = Vec::new();
            for (k, raw, dom) in [
                ("kappa", &p.kappa, Domain::Any),
                ("w0", &p.w0, Domain::Positive),
                ("delta", &p.delta, Domain::NonNegative),
            ] {
                match raw {
                    None => {
                        v.err(pp, format!("missing `{k}`: a second-order plant kappa w0^2 / (s^2 + 2 delta w0 s + w0^2) needs kappa, w0, delta"));
                        vals.push(None);
                    }
                    Some(g) => {
                        let g = v.grid_in(g, &pp.key(k), dom, format!("plant:{name}:{k}"));
                        if let Some(g) = &g {
                            axes.push(FamilyAxis::SecondOrder {
                                name: k,
                                grid: g.clone(),
                            });
                        }
                        vals.push(g.map(|g| g.get(0)));
                    }
                }
            }
            match vals.as_slice() {
                [Some(k), Some(w), Some(d)] => (
                    PlantKind::SecondOrder,
                    Some(PlantModel::Continuous(second_order(*k, *w, *d))),
                ),
                _ => (PlantKind::SecondOrder, None),
            }
        }
        PlantKindName::Markov => {
            v.foreign(
                pp,
                &keys_not_of(&p, &["markov", "path", "inputs"]),
                "a markov plant",
                "markov (h_0, h_1, ... of a single-input single-output plant) or path (a .csv or .npy file) with inputs, and dt",
            );
            let dt = own_dt(v, &p, pp, &name, "a markov plant", "a markov plant");
            match (markov_blocks(v, &p, pp, dt), dt) {
                (Some((blocks, outputs)), Some(dt)) => (
                    PlantKind::Markov,
                    Some(PlantModel::Markov(MarkovModel {
                        blocks: Arc::new(blocks),
                        outputs,
                        dt,
                    })),
                ),
                _ => (PlantKind::Markov, None),
            }
        }
    };
    if kind != PlantKind::Discrete && kind != PlantKind::Continuous {
        // only the keys that make sense for realised plants
    }

    // scales
    if kind == PlantKind::Markov && p.x0.is_some() {
        v.err(&pp.key("x0"), "a markov plant has no state, so no initial state x0: its trials start from rest (y = G u); remove x0");
    }
    if let Some(scale) = p.scale {
        let (list, is_list) = scale.into_vec();
        let mut seen = HashSet::new();
        for (j, s) in list.into_iter().enumerate() {
            let sp_ = if is_list {
                pp.key("scale").index(j)
            } else {
                pp.key("scale")
            };
            let (names, matrices): (&[&str], &[MatrixName]) = match kind {
                PlantKind::Discrete => (&["Ad", "Bd", "C", "D"], &STATE_SPACE_MATRICES),
                PlantKind::Markov => (&["H"], &[MatrixName::H]),
                _ => (&["A", "B", "C", "D"], &STATE_SPACE_MATRICES),
            };
            let m = match s.matrix.as_deref() {
                None => {
                    v.err(
                        &sp_,
                        format!(
                            "missing `matrix`: which matrix to scale, one of {}",
                            names.join(", ")
                        ),
                    );
                    None
                }
                Some(m) => match names.iter().position(|n| *n == m) {
                    Some(k) => Some((matrices[k], names[k])),
                    None => {
                        let hint = crate::suggest::did_you_mean(m, names.iter().copied());
                        v.err(
                            &sp_.key("matrix"),
                            format!(
                                "`{m}` is not a matrix of this plant; {hint}expected one of {}",
                                names.join(", ")
                            ),
                        );
                        None
                    }
                },
            };
            let g = match &s.by {
                None => {
                    v.err(&sp_, "missing `by`: the factor(s), a number or a grid");
                    None
                }
                Some(g) => v.grid_in(
                    g,
                    &sp_.key("by"),
                    Domain::Any,
                    format!("plant:{name}:scale:{}", s.matrix.as_deref().unwrap_or("")),
                ),
            };
            if let (Some((m, label)), Some(g)) = (m, g) {
                if !seen.insert(m) {
                    v.err(
                        &sp_.key("matrix"),
                        format!("{label} is scaled twice; combine the factors in one grid"),
                    );
                }
                let mat = base
                    .as_ref()
                    .and_then(PlantModel::state_space)
                    .and_then(|ss| match m {
                        MatrixName::A => Some(&ss.a),
                        MatrixName::B => Some(&ss.b),
                        MatrixName::C => Some(&ss.c),
                        MatrixName::D => Some(&ss.d),
                        // Markov parameters that are all zero are refused as they are read.
                        MatrixName::H => None,
                    });
                if mat.is_some_and(|mat| mat.data.iter().all(|x| *x == 0.0)) && g.len() > 1 {
                    v.err(
                        &sp_.key("matrix"),
                        format!("{label} is all zeros, so scaling it changes nothing"),
                    );
                }
                axes.push(FamilyAxis::Scale { matrix: m, grid: g });
            }
        }
    }

    let base = base?;
    let n = base.states();
    let x0 = match &p.x0 {
        None => vec![0.0; n],
        Some(_) if kind == PlantKind::Markov => Vec::new(),
        Some(x) => {
            if x.len() != n {
                v.err(
                    &pp.key("x0"),
                    format!(
                        "x0 has {} entries but the plant has n = {n} states",
                        x.len()
                    ),
                );
            }
            v.finite_list(&pp.key("x0"), x)
        }
    };

    // sampling
    let dt = if let Some(dt) = base.own_dt() {
        Some(Grid::scalar(dt))
    } else {
        match &p.dt {
            Some(g) => v.grid_in(
                g,
                &pp.key("dt"),
                Domain::Positive,
                format!("plant:{name}:dt"),
            ),
            None => match g_dt {
                Some(g) => Some(g.clone()),
                None => {
                    v.err(
                        pp,
                        "no sampling step: set `dt` under [sampling] or on this plant",
                    );
                    None
                }
            },
        }
    };
    let own = RawSampling {
        dt: None,
        horizon: p.horizon.clone(),
        samples: p.samples.clone(),
    };
    let (length, len_path) = match resolve_length(v, &own, pp, &format!("plant:{name}")) {
        Some(l) => {
            let k = if matches!(l, Length::Horizon(_)) {
                "horizon"
            } else {
                "samples"
            };
            (Some(l), pp.key(k))
        }
        None if own.horizon.is_some() || own.samples.is_some() => (None, pp.clone()),
        None => match g_len {
            Some(l) => {
                let k = if matches!(l, Length::Horizon(_)) {
                    "horizon"
                } else {
                    "samples"
                };
                (Some(l.clone()), sp.key(k))
            }
            None => {
                v.err(pp, "no trial length: set `horizon` (seconds) or `samples` (N) under [sampling] or on this plant");
                (None, pp.clone())
            }
        },
    };
    let (dt, length) = (dt?, length?);
    // every (dt, length) pair must give a whole number of steps and N >= 2
    match &length {
        Length::Horizon(h) => {
            // All pairs when there are at most CHECK_CAP of them; otherwise every dt with the
            // first horizon and every horizon with the first dt (which covers a grid on one axis
            // with a single value on the other, the usual case).
            let pairs: Box<dyn Iterator<Item = (f64, f64)> + '_> =
                if dt.len().saturating_mul(h.len()) <= CHECK_CAP {
                    Box::new(dt.iter().flat_map(|d| h.iter().map(move |t| (d, t))))
                } else {
                    let (d0, t0) = (dt.get(0), h.get(0));
                    Box::new(
                        dt.iter()
                            .take(CHECK_CAP as usize)
                            .map(move |d| (d, t0))
                            .chain(h.iter().take(CHECK_CAP as usize).map(move |t| (d0, t))),
                    )
                };
            for (d, t) in pairs {
                match samples_for(t, d) {
                    None => {
                        v.err(
                            &len_path,
                            format!(
                                "horizon {t} s is not a whole number of steps of dt = {d} s ({:.4} steps); choose T as a multiple of dt, or give samples = N instead",
                                t / d
                            ),
                        );
                        break;
                    }
                    Some(n) if n < 2 => {
                        v.err(&len_path, format!("horizon {t} s with dt = {d} s gives N = {n} sample(s); a trial needs at least 2"));
                        break;
                    }
                    Some(_) => {}
                }
            }
        }
        Length::Samples(g) => {
            if g.bounds().0 < 2.0 {
                v.err(
                    &len_path,
                    format!("samples must be at least 2, got {}", g.bounds().0),
                );
            } else if g.bounds().1 >= u32::MAX as f64 {
                v.err(&len_path, "samples is too large");
            }
        }
    }
    let spec = PlantSpec {
        name: Arc::from(name.as_str()),
        kind,
        base,
        axes,
        x0,
        dt,
        length,
    };
    if spec.case_len().is_none() {
        v.err(
            pp,
            "this plant's family and sampling grids have more than 2^64 points",
        );
        return None;
    }
    if let PlantModel::Markov(mk) = &spec.base {
        // The longest trial needs h_0..h_(N-1).
        let longest = (0..spec.sampling_len().unwrap_or(0).min(CHECK_CAP))
            .map(|k| spec.sampling(k).n_samples)
            .max()
            .unwrap_or(0);
        if longest > mk.len() {
            let given = if p.path.is_some() {
                "the file gives"
            } else {
                "`markov` lists"
            };
            v.err(
                &len_path,
                format!(
                    "a trial of N = {longest} samples needs the Markov parameters h_0..h_{}, but {given} {}; shorten the trial to at most {} samples ({} s) or give more parameters",
                    longest - 1,
                    mk.len(),
                    mk.len(),
                    (mk.len() - 1) as f64 * mk.dt
                ),
            );
        }
    }
    Some((spec, SamplingOrigin { length: len_path }))
}

/// A quantity with an optional unit.
enum Unit {
    Angle,
    Frequency,
    Plain,
}

fn quantity(v: &mut V<'_>, q: &RawQuantity, path: &FieldPath, unit: Unit) -> Option<f64> {
    let (num, u) = match q {
        RawQuantity::Number(x) => (*x, None),
        RawQuantity::Text(s) => {
            let s = s.trim();
            let split = s
                .find(|c: char| {
                    c.is_whitespace() || c.is_ascii_alphabetic() && c != 'e' && c != 'E'
                })
                .unwrap_or(s.len());
            let (a, b) = s.split_at(split);
            match a.trim().parse::<f64>() {
                Ok(x) => (x, Some(b.trim().to_owned())),
                Err(_) => {
                    v.err(path, format!("`{s}` is not a number with a unit; write e.g. \"30 deg\", \"1 Hz\", \"6.28 rad/s\""));
                    return None;
                }
            }
        }
    };
    if !num.is_finite() {
        v.err(path, format!("must be a finite number, got {num}"));
        return None;
    }
    let val = match (unit, u.as_deref()) {
        (Unit::Frequency, None) => {
            v.err(
                path,
                format!("a frequency needs its unit: write \"{num} Hz\" or \"{num} rad/s\""),
            );
            return None;
        }
        (Unit::Frequency, Some("Hz" | "hz")) => 2.0 * std::f64::consts::PI * num,
        (Unit::Frequency, Some("rad/s")) => num,
        (Unit::Angle | Unit::Plain, None) => num,
        (Unit::Angle | Unit::Plain, Some("rad")) => num,
        (Unit::Angle | Unit::Plain, Some("deg")) => deg(num),
        (u, Some(other)) => {
            let allowed: &[&str] = match u {
                Unit::Frequency => &["Hz", "rad/s"],
                _ => &["deg", "rad"],
            };
            let hint = crate::suggest::did_you_mean(other, allowed.iter().copied());
            v.err(
                path,
                format!("unknown unit `{other}`; {hint}use {}", allowed.join(" or ")),
            );
            return None;
        }
    };
    if !val.is_finite() {
        let canonical = match u.as_deref() {
            Some("Hz" | "hz") => "rad/s",
            Some("deg") => "rad",
            _ => "",
        };
        v.err(
            path,
            format!("{num:?} {} is {val} {canonical} after conversion: too large to compute with; use a smaller value", u.as_deref().unwrap_or("")),
        );
        return None;
    }
    Some(crate::grid::normalise_zero(val))
}

fn resolve_references(
    v: &mut V<'_>,
    raw: Option<Vec<RawReference>>,
    at: &FieldPath,
) -> Vec<Reference> {
    let raw = raw.unwrap_or_default();
    if raw.is_empty() {
        v.err(
            at,
            "a study needs at least one reference: add a [[references]] table",
        );
        return Vec::new();
    }
    let mut names: HashMap<String, usize> = HashMap::new();
    let mut out = Vec::new();
    for (i, r) in raw.into_iter().enumerate() {
        let rp = at.index(i);
        let name = match &r.name {
            Some(n) if !n.trim().is_empty() => {
                if let Some(j) = names.insert(n.clone(), i) {
                    v.err(&rp.key("name"), format!("duplicate reference name `{n}` (also references[{j}]); names must be unique"));
                }
                n.clone()
            }
            _ => {
                v.err(&rp, "missing `name` (e.g. name = \"sine\")");
                format!("references[{i}]")
            }
        };
        if let Some(r) = resolve_reference(v, r, name, &rp) {
            out.push(r);
        }
    }
    // identical signals would give duplicate job keys
    let mut seen: HashMap<[u8; 32], usize> = HashMap::new();
    for (i, r) in out.iter().enumerate() {
        if let Some(j) = seen.insert(reference_digest(r), i) {
            v.err(
                &at.index(i),
                format!(
                    "is the same signal as references[{j}] (`{}`); remove one",
                    out[j].name
                ),
            );
        }
    }
    out
}

fn resolve_reference(
    v: &mut V<'_>,
    r: RawReference,
    name: String,
    rp: &FieldPath,
) -> Option<Reference> {
    let Some(kind) = r.kind else {
        v.err(rp, "missing `kind`: one of \"sine\", \"sum-of-sines\", \"piecewise-constant\", \"polynomial\", \"ramp\", \"csv\", \"npy\"");
        return None;
    };
    use ReferenceKindName as K;
    let keys: [(&str, bool); 11] = [
        ("amplitude", r.amplitude.is_some()),
        ("frequency", r.frequency.is_some()),
        ("phase", r.phase.is_some()),
        ("offset", r.offset.is_some()),
        ("terms", r.terms.is_some()),
        ("breakpoints", r.breakpoints.is_some()),
        ("values", r.values.is_some()),
        ("coefficients", r.coefficients.is_some()),
        ("slope", r.slope.is_some()),
        ("path", r.path.is_some()),
        ("output", r.output.is_some()),
    ];
    let (kname, allowed): (&str, &[&str]) = match kind {
        K::Sine => (
            "a sine reference",
            &["amplitude", "frequency", "phase", "offset", "output"],
        ),
        K::SumOfSines => ("a sum-of-sines reference", &["terms", "offset", "output"]),
        K::PiecewiseConstant => (
            "a piecewise-constant reference",
            &["breakpoints", "values", "output"],
        ),
        K::Polynomial => ("a polynomial reference", &["coefficients", "output"]),
        K::Ramp => ("a ramp reference", &["slope", "offset", "output"]),
        K::Csv => ("a csv reference", &["path"]),
        K::Npy => ("an npy reference", &["path"]),
    };
    let stray: Vec<(&str, bool)> = keys
        .iter()
        .filter(|(k, _)| !allowed.contains(k))
        .copied()
        .collect();
    v.foreign(rp, &stray, kname, &allowed.join(", "));
    let output = r
        .output
        .map(|o| o as usize)
        .or(if matches!(kind, K::Csv | K::Npy) {
            None
        } else {
            Some(0)
        });
    let need = |v: &mut V<'_>, k: &str, what: &str| {
        v.err(rp, format!("missing `{k}`: {kname} needs {what}"))
    };
    let term = |v: &mut V<'_>,
                a: &Option<RawQuantity>,
                f: &Option<RawQuantity>,
                ph: &Option<RawQuantity>,
                at: &FieldPath|
     -> Option<SineTerm> {
        let amplitude = match a {
            Some(q) => quantity(v, q, &at.key("amplitude"), Unit::Angle),
            None => {
                v.err(
                    at,
                    "missing `amplitude` (a number in output units, or e.g. \"30 deg\")",
                );
                None
            }
        };
        let omega = match f {
            Some(q) => quantity(v, q, &at.key("frequency"), Unit::Frequency),
            None => {
                v.err(
                    at,
                    "missing `frequency` (with its unit, e.g. \"1 Hz\" or \"5 rad/s\")",
                );
                None
            }
        };
        let phase = match ph {
            Some(q) => quantity(v, q, &at.key("phase"), Unit::Angle),
            None => Some(0.0),
        };
        Some(SineTerm {
            amplitude: amplitude?,
            omega: omega?,
            phase: phase?,
        })
    };
    let offset = match &r.offset {
        Some(q) if allowed.contains(&"offset") => quantity(v, q, &rp.key("offset"), Unit::Plain),
        _ => Some(0.0),
    };
    let signal = match kind {
        K::Sine => {
            let t = term(v, &r.amplitude, &r.frequency, &r.phase, rp);
            Signal::Sine {
                term: t?,
                offset: offset?,
            }
        }
        K::SumOfSines => {
            let Some(terms) = &r.terms else {
                need(
                    v,
                    "terms",
                    "terms = [{ amplitude = ..., frequency = \"... Hz\", phase = ... }, ...]",
                );
                return None;
            };
            if terms.is_empty() {
                v.err(&rp.key("terms"), "terms is empty: give at least one sine");
                return None;
            }
            let ts: Vec<Option<SineTerm>> = terms
                .iter()
                .enumerate()
                .map(|(j, t)| {
                    term(
                        v,
                        &t.amplitude,
                        &t.frequency,
                        &t.phase,
                        &rp.key("terms").index(j),
                    )
                })
                .collect();
            Signal::SumOfSines {
                terms: ts.into_iter().collect::<Option<Vec<_>>>()?,
                offset: offset?,
            }
        }
        K::PiecewiseConstant => {
            let (Some(bp), Some(vals)) = (&r.breakpoints, &r.values) else {
                if r.breakpoints.is_none() {
                    need(
                        v,
                        "breakpoints",
                        "breakpoints (switching times in seconds) and values",
                    );
                }
                if r.values.is_none() {
                    need(v, "values", "values (one more than breakpoints)");
                }
                return None;
            };
            let bp = v.finite_list(&rp.key("breakpoints"), bp);
            let vals: Vec<Option<f64>> = vals
                .iter()
                .enumerate()
                .map(|(j, q)| quantity(v, q, &rp.key("values").index(j), Unit::Plain))
                .collect();
            let vals: Vec<f64> = vals.into_iter().collect::<Option<Vec<_>>>()?;
            for (j, w) in bp.windows(2).enumerate() {
                if w[1] <= w[0] {
                    v.err(
                        &rp.key("breakpoints").index(j + 1),
                        format!(
                            "breakpoints must increase strictly: {} follows {}",
                            w[1], w[0]
                        ),
                    );
                }
            }
            if bp.first().is_some_and(|b| *b <= 0.0) {
                v.err(&rp.key("breakpoints").index(0), "breakpoints are switching times after t = 0 and must be > 0 (values[0] holds from t = 0)");
            }
            if vals.len() != bp.len() + 1 {
                v.err(
                    &rp.key("values"),
                    format!("values needs one more entry than breakpoints ({} breakpoints, so {} values), got {}", bp.len(), bp.len() + 1, vals.len()),
                );
                return None;
            }
            Signal::PiecewiseConstant {
                breakpoints: bp,
                values: vals,
            }
        }
        K::Polynomial => {
            let Some(c) = &r.coefficients else {
                need(
                    v,
                    "coefficients",
                    "coefficients = [c0, c1, ...] (ascending powers of t)",
                );
                return None;
            };
            if c.is_empty() {
                v.err(&rp.key("coefficients"), "coefficients is empty");
                return None;
            }
            Signal::Polynomial {
                coefficients: v.finite_list(&rp.key("coefficients"), c),
            }
        }
        K::Ramp => {
            let Some(s) = r.slope else {
                need(v, "slope", "slope (units per second) and optionally offset");
                return None;
            };
            let s = v.finite(&rp.key("slope"), s);
            Signal::Polynomial {
                coefficients: vec![offset?, s],
            }
        }
        K::Csv | K::Npy => {
            let Some(p) = &r.path else {
                need(v, "path", "path = \"file\" (relative to the study file)");
                return None;
            };
            let full: PathBuf = v.base_dir.join(p);
            let loaded = if kind == K::Csv {
                crate::data::load_csv(&full, p)
            } else {
                crate::data::load_npy(&full, p)
            };
            match loaded {
                Ok(l) => Signal::Data {
                    source: p.clone(),
                    time: l.time,
                    columns: Arc::new(l.columns),
                },
                Err(e) => {
                    v.err(&rp.key("path"), e);
                    return None;
                }
            }
        }
    };
    Some(Reference {
        name,
        output,
        signal,
    })
}

fn resolve_laws(v: &mut V<'_>, raw: Option<Vec<RawLaw>>, at: &FieldPath) -> Vec<LawSpec> {
    let raw = raw.unwrap_or_default();
    if raw.is_empty() {
        v.err(at, "a study needs at least one learning law: add a [[laws]] table with law = \"fast\" (or open-loop-difference, p-type, pd-type)");
        return Vec::new();
    }
    let mut out: Vec<(usize, LawSpec)> = Vec::new();
    for (i, l) in raw.into_iter().enumerate() {
        let lp = at.index(i);
        if let Some(s) = resolve_law(v, l, &lp) {
            out.push((i, s));
        }
    }
    // two entries of one law whose grids can share a point would repeat job keys
    for a in 0..out.len() {
        for b in a + 1..out.len() {
            let ((ia, la), (ib, lb)) = (&out[a], &out[b]);
            if la.kind == lb.kind && may_overlap(la, lb) {
                v.err(
                    &at.index(*ib),
                    format!(
                        "laws[{ia}] and laws[{ib}] are both `{}` and their gain grids share values in every gain, so they may contain the same point twice; merge them into one entry or make one gain's values disjoint",
                        la.kind
                    ),
                );
            }
        }
    }
    out.into_iter().map(|(_, s)| s).collect()
}

/// Whether every gain's value sets of two same-law entries intersect (a necessary condition
/// for a shared point). Grids larger than the check cap are assumed to intersect.
fn may_overlap(a: &LawSpec, b: &LawSpec) -> bool {
    let values = |l: &LawSpec, g: GainName| -> Option<HashSet<u64>> {
        for axis in &l.axes {
            if let Some(k) = axis.gains.iter().position(|x| *x == g) {
                let grid = &axis.grids[k];
                if grid.len() > CHECK_CAP {
                    return None;
                }
                return Some(grid.iter().map(f64::to_bits).collect());
            }
        }
        Some(HashSet::new())
    };
    a.kind
        .gains()
        .iter()
        .all(|g| match (values(a, *g), values(b, *g)) {
            (Some(x), Some(y)) => !x.is_disjoint(&y),
            _ => true,
        })
}

fn resolve_law(v: &mut V<'_>, l: RawLaw, lp: &FieldPath) -> Option<LawSpec> {
    let Some(name) = l.law else {
        v.err(
            lp,
            "missing `law`: one of \"fast\", \"open-loop-difference\", \"p-type\", \"pd-type\"",
        );
        return None;
    };
    let kind = match name {
        LawName::Fast => LawKind::Fast,
        LawName::OpenLoopDifference => LawKind::OpenLoopDifference,
        LawName::PType => LawKind::PType,
        LawName::PdType => LawKind::PdType,
    };
    let takes: Vec<&str> = kind.gains().iter().map(|g| g.name()).collect();
    let gp = lp.key("gains");
    let gains = l.gains.unwrap_or_default();
    let given: [(GainName, &Option<RawGrid>); 6] = [
        (GainName::Lp1, &gains.lp1),
        (GainName::Ld1, &gains.ld1),
        (GainName::Lp2, &gains.lp2),
        (GainName::Ld2, &gains.ld2),
        (GainName::Lp, &gains.lp),
        (GainName::Ld, &gains.ld),
    ];
    let mut grids: HashMap<GainName, Grid> = HashMap::new();
    let mut missing = Vec::new();
    let mut ok = true;
    for (g, raw) in given {
        let belongs = kind.gains().contains(&g);
        match (raw, belongs) {
            (Some(raw), true) => match v.grid_in(
                raw,
                &gp.key(g.name()),
                Domain::Any,
                format!("law:{kind}:{}", g.name()),
            ) {
                Some(grid) => {
                    grids.insert(g, grid);
                }
                None => ok = false,
            },
            (Some(_), false) => {
                v.err(
                    &gp.key(g.name()),
                    format!(
                        "the {kind} law has no gain {}; its gains are {}",
                        g.name(),
                        takes.join(", ")
                    ),
                );
                ok = false;
            }
            (None, true) => missing.push(g.name()),
            (None, false) => {}
        }
    }
    if !missing.is_empty() {
        v.err(
            &gp,
            format!(
                "the {kind} law needs {}; missing {} (write 0 for a gain you do not want)",
                takes.join(", "),
                missing.join(", ")
            ),
        );
        ok = false;
    }
    // zipped groups
    let mut axes = Vec::new();
    let mut used: HashSet<GainName> = HashSet::new();
    for (j, group) in l.zip.unwrap_or_default().iter().enumerate() {
        let zp = lp.key("zip").index(j);
        if group.len() < 2 {
            v.err(
                &zp,
                "a zipped group needs at least two gains, e.g. [\"lp1\", \"ld1\"]",
            );
            ok = false;
            continue;
        }
        let mut names = Vec::new();
        for (k, gname) in group.iter().enumerate() {
            match GainName::from_name(gname).filter(|g| kind.gains().contains(g)) {
                Some(g) => {
                    if !used.insert(g) {
                        v.err(&zp.index(k), format!("{gname} appears in more than one place in zip; a gain can be zipped once"));
                        ok = false;
                    }
                    names.push(g);
                }
                None => {
                    let hint = crate::suggest::did_you_mean(gname, takes.iter().copied());
                    v.err(
                        &zp.index(k),
                        format!(
                            "`{gname}` is not a gain of the {kind} law; {hint}its gains are {}",
                            takes.join(", ")
                        ),
                    );
                    ok = false;
                }
            }
        }
        if !ok {
            continue;
        }
        let gs: Vec<Grid> = names.iter().filter_map(|g| grids.get(g).cloned()).collect();
        if gs.len() != names.len() {
            continue;
        }
        let lens: Vec<u64> = gs.iter().map(Grid::len).collect();
        if lens.iter().any(|n| *n != lens[0]) {
            let desc: Vec<String> = names
                .iter()
                .zip(&lens)
                .map(|(g, n)| format!("{} has {n}", g.name()))
                .collect();
            v.err(
                &zp,
                format!("zipped gains must have equal lengths: {}", desc.join(", ")),
            );
            ok = false;
            continue;
        }
        if lens[0] <= CHECK_CAP {
            let mut seen = HashSet::new();
            for p in 0..lens[0] {
                let t: Vec<u64> = gs.iter().map(|g| g.get(p).to_bits()).collect();
                if !seen.insert(t) {
                    v.err(&zp, format!("zipped point {p} repeats an earlier point; every point must be distinct"));
                    ok = false;
                    break;
                }
            }
        }
        axes.push(GainAxis {
            gains: names,
            grids: gs,
        });
    }
    for g in kind.gains() {
        if !used.contains(g) {
            if let Some(grid) = grids.get(g) {
                axes.push(GainAxis {
                    gains: vec![*g],
                    grids: vec![grid.clone()],
                });
            }
        }
    }
    // constraints
    let mut allowed: Vec<&str> = takes.clone();
    if kind != LawKind::PdType {
        allowed.extend(["k1", "k2"]);
    }
    let mut constraints = Vec::new();
    for (j, text) in l.constraints.unwrap_or_default().iter().enumerate() {
        let cp = lp.key("constraints").index(j);
        match Constraint::parse(text, &CONSTRAINT_VARS) {
            Ok(c) => {
                let bad: Vec<&str> = c
                    .vars_used()
                    .into_iter()
                    .map(|i| CONSTRAINT_VARS[i])
                    .filter(|n| !allowed.contains(n))
                    .collect();
                if let Some(b) = bad.first() {
                    v.err(
                        &cp,
                        format!(
                            "`{b}` is not a gain of the {kind} law; its constraints may use {}",
                            allowed.join(", ")
                        ),
                    );
                    ok = false;
                } else {
                    constraints.push(c);
                }
            }
            Err(e) => {
                let col = e.column;
                let e = if e.message.starts_with("unknown name") {
                    let word = e.message.split('`').nth(1).unwrap_or("");
                    let hint = crate::suggest::did_you_mean(word, allowed.iter().copied());
                    format!("at character {}: unknown name `{word}`; {hint}this law's constraints may use {}", e.column, allowed.join(", "))
                } else {
                    e.to_string()
                };
                let mut d = Diagnostic::at(&cp, e);
                d.char_in_value = Some(col);
                v.errs.push(d);
                ok = false;
            }
        }
    }
    if !ok {
        return None;
    }
    let spec = LawSpec {
        kind,
        label: l.label.unwrap_or_else(|| kind.name().to_owned()),
        axes,
        constraints,
    };
    match spec.grid_len() {
        None => {
            v.err(&gp, "this law's gain grid has more than 2^64 points");
            return None;
        }
        // The first accepted point ends the scan; only a grid the constraints (nearly) empty is
        // walked in full, as counting its jobs does anyway.
        Some(n)
            if !spec.constraints.is_empty() && !(0..n).any(|i| spec.accepts(&spec.point(i))) =>
        {
            v.err(
                &lp.key("constraints"),
                if n == 1 {
                    "the constraints drop the only gain point; loosen them".to_owned()
                } else {
                    format!("the constraints drop every one of the {n} gain points; loosen them")
                },
            );
            return None;
        }
        _ => {}
    }
    Some(spec)
}

fn pnorm(v: &mut V<'_>, p: &RawP, path: &FieldPath) -> Option<PNorm> {
    match p {
        RawP::Number(x) if x.is_infinite() && *x > 0.0 => Some(PNorm::Inf),
        RawP::Number(x) if x.is_finite() && *x >= 1.0 => Some(PNorm::P(*x)),
        RawP::Number(x) => {
            v.err(
                path,
                format!("p must be >= 1 (or \"inf\" for the sup norm), got {x}"),
            );
            None
        }
        RawP::Text(s) if matches!(s.as_str(), "inf" | "sup" | "infinity") => Some(PNorm::Inf),
        RawP::Text(s) => {
            v.err(
                path,
                format!("`{s}` is not a norm: give p >= 1 as a number, or \"inf\""),
            );
            None
        }
    }
}

/// Longest column-name suffix of a recorded norm (ilc-store's `NormSet` refuses longer ones).
const MAX_NORM_SUFFIX: usize = 48;

/// A recorded p or lambda names result columns (`err_lp_3_5`, `final_err_lambda_5`) by its
/// decimal digits: a value with too many of them cannot name a column.
fn column_suffix_fits(v: &mut V<'_>, path: &FieldPath, what: &str, prefix: &str, x: f64) {
    let digits = format!("{x}");
    if prefix.len() + digits.len() > MAX_NORM_SUFFIX {
        v.err(
            path,
            format!(
                "{what} = {x:e} has {} characters in decimal ({digits:.20}...), too many to name its result columns (at most {}); use a value with fewer digits",
                digits.len(),
                MAX_NORM_SUFFIX - prefix.len()
            ),
        );
    }
}

fn resolve_run(v: &mut V<'_>, r: RawRun, rp: &FieldPath, plants: &[ResolvedPlant]) -> RunSettings {
    let mut s = RunSettings::default();
    if let Some(m) = r.max_trials {
        if m < 1 || m > i64::from(u32::MAX) {
            v.err(
                &rp.key("max_trials"),
                format!("max_trials must be at least 1, got {m}"),
            );
        } else {
            s.max_trials = m as u32;
        }
    }
    if let Some(t) = r.tolerance {
        if t.is_finite() && t > 0.0 {
            s.tolerance = t;
        } else {
            v.err(
                &rp.key("tolerance"),
                format!("tolerance must be a finite number > 0, got {t}"),
            );
        }
    }
    if let Some(p) = &r.tolerance_norm {
        if let Some(p) = pnorm(v, p, &rp.key("tolerance_norm")) {
            s.tolerance_norm = p;
        }
    }
    if let Some(d) = r.divergence {
        if d.is_finite() && d > 0.0 {
            s.divergence = d;
        } else {
            v.err(
                &rp.key("divergence"),
                format!("divergence must be a finite number > 0, got {d}"),
            );
        }
    }
    if s.divergence <= s.tolerance {
        v.err(
            &rp.key("divergence"),
            format!(
                "divergence ({}) must exceed tolerance ({})",
                s.divergence, s.tolerance
            ),
        );
    }
    if let Some(ns) = &r.norms {
        let mut out = Vec::new();
        for (i, p) in ns.iter().enumerate() {
            if let Some(p) = pnorm(v, p, &rp.key("norms").index(i)) {
                if let PNorm::P(x) = p {
                    column_suffix_fits(v, &rp.key("norms").index(i), "p", "lp_", x);
                }
                if out.contains(&p) {
                    v.err(
                        &rp.key("norms").index(i),
                        format!("p = {p} is listed twice"),
                    );
                }
                out.push(p);
            }
        }
        s.norms = out;
    }
    if let Some(ls) = &r.lambdas {
        let mut out: Vec<f64> = Vec::new();
        for (i, l) in ls.iter().enumerate() {
            if !(l.is_finite() && *l > 0.0) {
                v.err(
                    &rp.key("lambdas").index(i),
                    format!("lambda must be a finite number > 0, got {l}"),
                );
            } else if out.contains(l) {
                v.err(
                    &rp.key("lambdas").index(i),
                    format!("lambda = {l} is listed twice"),
                );
            } else {
                column_suffix_fits(v, &rp.key("lambdas").index(i), "lambda", "lambda_", *l);
                out.push(*l);
            }
        }
        s.lambdas = out;
    }
    if let Some(e) = r.e0 {
        s.e0 = match e {
            E0Name::E1 => E0Convention::E1,
            E0Name::Zero => E0Convention::Zero,
        };
    }
    match &r.lead {
        None => {}
        Some(RawLead::Text(t)) if t == "auto" => s.lead = Lead::Auto,
        Some(RawLead::Text(t)) => v.err(
            &rp.key("lead"),
            format!("`{t}` is not a lead: give \"auto\" or a whole number of samples >= 0"),
        ),
        Some(RawLead::Number(n)) => {
            if *n < 0 || *n > i64::from(u32::MAX) {
                v.err(
                    &rp.key("lead"),
                    format!("lead must be \"auto\" or a whole number of samples >= 0, got {n}"),
                );
            } else {
                s.lead = Lead::Samples(*n as u32);
                for (i, (p, _)) in plants.iter().enumerate() {
                    let min_n = (0..p.sampling_len().unwrap_or(0).min(CHECK_CAP))
                        .map(|k| p.sampling(k).n_samples)
                        .min();
                    if let Some(m) = min_n {
                        if *n as usize >= m {
                            v.err(&rp.key("lead"), format!("lead {n} is not shorter than the {m} samples of plants[{i}] (`{}`)", p.name));
                            break;
                        }
                    }
                }
            }
        }
    }
    if let Some(u) = r.initial_input {
        let (vals, is_list) = u.into_vec();
        let up = rp.key("initial_input");
        let vals = v.finite_list(&up, &vals);
        if !is_list {
            s.initial_input = InitialInput::Constant(vals[0]);
        } else {
            for (i, (p, _)) in plants.iter().enumerate() {
                let r = p.base.inputs();
                if r != vals.len() {
                    v.err(&up, format!("initial_input lists {} values but plants[{i}] (`{}`) has {r} input(s); give one per input, or a single number", vals.len(), p.name));
                    break;
                }
            }
            s.initial_input = InitialInput::PerInput(vals);
        }
    }
    if let Some(b) = r.stop_on_tolerance {
        s.stop_on_tolerance = b;
    }
    s
}

fn resolve_perturbation(
    v: &mut V<'_>,
    p: RawPerturbation,
    study_seed: Option<u64>,
    pp: &FieldPath,
) -> Perturbation {
    let mut out = Perturbation {
        replicates: 1,
        ..Default::default()
    };
    for (k, val, slot) in [
        ("x0_sigma", p.x0_sigma, &mut out.x0_sigma),
        ("noise_sigma", p.noise_sigma, &mut out.noise_sigma),
    ] {
        if let Some(x) = val {
            if x.is_finite() && x >= 0.0 {
                *slot = crate::grid::normalise_zero(x);
            } else {
                v.err(
                    &pp.key(k),
                    format!("{k} is a standard deviation: a finite number >= 0, got {x}"),
                );
            }
        }
    }
    if let Some(n) = p.replicates {
        if n < 1 || n > i64::from(u32::MAX) {
            v.err(
                &pp.key("replicates"),
                format!("replicates must be at least 1, got {n}"),
            );
        } else {
            out.replicates = n as u32;
        }
    }
    if out.is_active() {
        out.seed = p.seed.or(study_seed);
        if out.seed.is_none() {
            v.err(pp, "random perturbations need a seed for reproducibility: add seed = <integer> here or under [study]");
        }
    } else {
        if out.replicates > 1 {
            v.err(&pp.key("replicates"), "replicates of an unperturbed job are identical: set x0_sigma or noise_sigma > 0, or drop replicates");
        }
        if p.seed.is_some() {
            v.err(
                &pp.key("seed"),
                "seed has nothing to draw: x0_sigma and noise_sigma are 0",
            );
        }
    }
    out
}

fn resolve_output(
    v: &mut V<'_>,
    o: RawOutput,
    name: &str,
    max_trials: u32,
    op: &FieldPath,
) -> OutputSettings {
    let dir = match o.dir {
        Some(d) if d.trim().is_empty() => {
            v.err(
                &op.key("dir"),
                "dir is empty; leave it out for results/<study name>/",
            );
            PathBuf::new()
        }
        Some(d) => PathBuf::from(d),
        None => Path::new("results").join(name),
    };
    let record = match o.record {
        None | Some(RecordName::Curves) => Record::Curves,
        Some(RecordName::Summary) => Record::Summary,
        Some(RecordName::Signals) => Record::Signals,
    };
    let mut trials = Vec::new();
    match (&o.signal_trials, record) {
        (None, Record::Signals) => v.err(op, "record = \"signals\" needs signal_trials = [...] (1-based trial numbers, e.g. [1, 2, 10, 15])"),
        (Some(_), Record::Summary | Record::Curves) => v.err(&op.key("signal_trials"), "signal_trials needs record = \"signals\""),
        (Some(ts), Record::Signals) => {
            if ts.is_empty() {
                v.err(&op.key("signal_trials"), "signal_trials is empty");
            }
            for (i, t) in ts.iter().enumerate() {
                let tp = op.key("signal_trials").index(i);
                if *t < 1 || *t > i64::from(max_trials) {
                    v.err(&tp, format!("trial {t} is outside 1..={max_trials} (trials are numbered from 1 up to run.max_trials)"));
                } else if trials.contains(&(*t as u32)) {
                    v.err(&tp, format!("trial {t} is listed twice"));
                } else {
                    trials.push(*t as u32);
                }
            }
            trials.sort_unstable();
        }
        (None, _) => {}
    }
    OutputSettings {
        dir,
        record,
        signal_trials: trials,
    }
}

/// Why a closed-form signal may not be finite on [0, t_end]: a bound on |yd(t)| (or on a sine's
/// argument) that overflows. `None` when every sample is finite.
fn overflow_on(signal: &Signal, t_end: f64) -> Option<String> {
    let sines = |terms: &[SineTerm], offset: f64| {
        let bound = terms
            .iter()
            .fold(offset.abs(), |b, t| b + t.amplitude.abs());
        if !bound.is_finite() {
            return Some(format!("|offset| + the amplitudes add up to {bound}, so yd(t) can overflow; use smaller amplitudes"));
        }
        terms.iter().find_map(|t| {
            let arg = t.omega.abs() * t_end + t.phase.abs();
            (!arg.is_finite()).then(|| format!("omega t + phase = {} rad/s x {t_end} s + {} rad overflows, so sin() of it is not a number; use a smaller frequency", t.omega, t.phase))
        })
    };
    match signal {
        Signal::Sine { term, offset } => sines(std::slice::from_ref(term), *offset),
        Signal::SumOfSines { terms, offset } => sines(terms, *offset),
        Signal::Polynomial { coefficients } => {
            let bound = coefficients
                .iter()
                .rev()
                .fold(0.0, |acc, c| acc * t_end + c.abs());
            (!bound.is_finite()).then(|| format!("|c0| + |c1| t + ... reaches {bound} at t = {t_end} s, so yd(t) can overflow; use smaller coefficients"))
        }
        Signal::PiecewiseConstant { .. } | Signal::Data { .. } => None,
    }
}

/// Checks that need plants, references and laws together.
fn cross_check(v: &mut V<'_>, plants: &[ResolvedPlant], refs: &[Reference], laws: &[LawSpec]) {
    let rp = FieldPath::root().key("references");
    let mut overflowing = HashSet::new();
    for (i, (p, _)) in plants.iter().enumerate() {
        // the last sample time of the plant's longest trial
        let t_end = (0..p.sampling_len().unwrap_or(0).min(CHECK_CAP))
            .map(|k| p.sampling(k))
            .map(|s| s.n_samples.saturating_sub(1) as f64 * s.dt)
            .fold(0.0, f64::max);
        for (j, rf) in refs.iter().enumerate() {
            if overflowing.contains(&j) {
                continue;
            }
            if let Some(why) = overflow_on(&rf.signal, t_end) {
                v.err(
                    &rp.index(j),
                    format!("is not finite on the time grid of plants[{i}] (`{}`, t up to {t_end} s): {why}", p.name),
                );
                overflowing.insert(j);
            }
        }
    }
    for (i, (p, origin)) in plants.iter().enumerate() {
        let (m, r) = (p.base.outputs(), p.base.inputs());
        if m != r && !laws.is_empty() {
            v.err(
                &FieldPath::root().key("plants").index(i),
                format!("has {r} input(s) and {m} output(s): scalar gains (multiples of the identity) need as many inputs as outputs"),
            );
        }
        for (j, rf) in refs.iter().enumerate() {
            let need = rf.outputs_needed();
            match &rf.signal {
                crate::reference::Signal::Data { .. } => {
                    if need != m {
                        v.err(&rp.index(j).key("path"), format!("has {need} column(s) but plants[{i}] (`{}`) has {m} output(s); give one column per output", p.name));
                        continue;
                    }
                    let ns = p.sampling_len().unwrap_or(0).min(CHECK_CAP);
                    for k in 0..ns {
                        let s = p.sampling(k);
                        if let Err(e) = rf.sample(s.dt, s.n_samples, m) {
                            v.err(
                                &rp.index(j).key("path"),
                                format!(
                                    "{e} (grid of plants[{i}] `{}`, from {})",
                                    p.name, origin.length
                                ),
                            );
                            break;
                        }
                    }
                }
                _ => {
                    if need > m {
                        v.err(
                            &rp.index(j).key("output"),
                            format!(
                                "output {} does not exist on plants[{i}] (`{}`), which has {m} output(s) numbered from 0",
                                need - 1,
                                p.name
                            ),
                        );
                    }
                }
            }
        }
    }
}
