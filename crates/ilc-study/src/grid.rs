//! Value axes ("grids"): a list, linspace, logspace, stepped range or seeded random draw.
//!
//! A grid is never materialised beyond what the file lists: [`Grid::get`] computes the i-th
//! value in O(1), random draws included (a counter-based generator), so a 10^9-point axis
//! costs nothing to hold.

use crate::error::Diagnostic;
use crate::path::FieldPath;
use crate::raw::RawGrid;

/// Largest number of points one grid may have (2^40, about 10^12).
pub const MAX_GRID_POINTS: u64 = 1 << 40;

/// Distribution of a random draw.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Distribution {
    /// Uniform on [low, high).
    Uniform,
    /// `exp` of a uniform on [ln low, ln high): equal mass per decade.
    LogUniform,
}

/// A resolved axis of values.
#[derive(Clone, Debug, PartialEq)]
pub enum Grid {
    /// Values as listed (a scalar is a list of one).
    List(Vec<f64>),
    /// `count` evenly spaced values from `start` to `stop`, both included.
    Linspace {
        /// First value.
        start: f64,
        /// Last value.
        stop: f64,
        /// Number of values (>= 2).
        count: u64,
    },
    /// `count` geometrically spaced values from `start` to `stop` (both > 0), both included.
    Logspace {
        /// First value.
        start: f64,
        /// Last value.
        stop: f64,
        /// Number of values (>= 2).
        count: u64,
    },
    /// `start, start + step, ...` up to `stop` (included when it is hit within 1e-9 steps).
    Range {
        /// First value.
        start: f64,
        /// Step (non-zero, pointing from start to stop).
        step: f64,
        /// Number of values.
        count: u64,
    },
    /// `count` seeded random draws.
    Random {
        /// The distribution.
        distribution: Distribution,
        /// Lower bound.
        low: f64,
        /// Upper bound.
        high: f64,
        /// Number of draws.
        count: u64,
        /// The seed (given, or derived from the study seed and the field path).
        seed: u64,
    },
}

impl Grid {
    /// A grid of one value.
    pub fn scalar(v: f64) -> Self {
        Grid::List(vec![v])
    }

    /// Number of values.
    pub fn len(&self) -> u64 {
        match self {
            Grid::List(v) => v.len() as u64,
            Grid::Linspace { count, .. }
            | Grid::Logspace { count, .. }
            | Grid::Range { count, .. }
            | Grid::Random { count, .. } => *count,
        }
    }

    /// True when the grid has no values (validation never produces one).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The `i`-th value (`i < len()`; out-of-range indices are clamped to the last value).
    pub fn get(&self, i: u64) -> f64 {
        let n = self.len().max(1);
        let i = i.min(n - 1);
        let v = match self {
            Grid::List(v) => v.get(i as usize).copied().unwrap_or(f64::NAN),
            Grid::Linspace { start, stop, count } => {
                if i == 0 {
                    *start
                } else if i + 1 == *count {
                    *stop
                } else {
                    // two roundings, symmetric in the ends: linspace(0.1, 0.5, 5)[2] is 0.3 exactly
                    let d = (*count - 1) as f64;
                    (start * (d - i as f64) + stop * i as f64) / d
                }
            }
            Grid::Logspace { start, stop, count } => {
                if i == 0 {
                    *start
                } else if i + 1 == *count {
                    *stop
                } else {
                    let (a, b) = (start.ln(), stop.ln());
                    (a + (b - a) * (i as f64 / (*count - 1) as f64)).exp()
                }
            }
            Grid::Range { start, step, .. } => start + step * i as f64,
            Grid::Random {
                distribution,
                low,
                high,
                seed,
                ..
            } => {
                let u = unit_draw(*seed, i);
                match distribution {
                    Distribution::Uniform => low + (high - low) * u,
                    Distribution::LogUniform => (low.ln() + (high.ln() - low.ln()) * u).exp(),
                }
            }
        };
        normalise_zero(v)
    }

    /// Smallest and largest value, computed without enumerating generated grids.
    pub fn bounds(&self) -> (f64, f64) {
        match self {
            Grid::List(v) => v
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                    (lo.min(x), hi.max(x))
                }),
            Grid::Linspace { start, stop, .. } | Grid::Logspace { start, stop, .. } => {
                (start.min(*stop), start.max(*stop))
            }
            Grid::Range { .. } => {
                let (a, b) = (self.get(0), self.get(self.len().saturating_sub(1)));
                (a.min(b), a.max(b))
            }
            Grid::Random { low, high, .. } => (*low, *high),
        }
    }

    /// Iterator over all values (lazy).
    pub fn iter(&self) -> impl Iterator<Item = f64> + '_ {
        (0..self.len()).map(move |i| self.get(i))
    }
}

/// -0.0 becomes 0.0 (so job keys agree).
pub(crate) fn normalise_zero(v: f64) -> f64 {
    if v == 0.0 {
        0.0
    } else {
        v
    }
}

/// SplitMix64 finaliser: a bijective mix of 64 bits.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The `i`-th uniform draw in [0, 1) of stream `seed` (53 random bits).
pub(crate) fn unit_draw(seed: u64, i: u64) -> f64 {
    let x = mix64(mix64(seed) ^ i.wrapping_mul(0xD2B7_4407_B1CE_6E93));
    (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Context for resolving grids: the seed to fall back on for random draws.
pub(crate) struct GridContext {
    /// The study seed, if any.
    pub study_seed: Option<u64>,
    /// Names the random stream of a draw without its own seed. It must not depend on where
    /// the table sits in the file (so reordering tables keeps the draws and the job keys):
    /// e.g. `law:fast:lp1`, `plant:arm:kappa`, `sampling:dt`.
    pub stream: String,
}

/// What values a grid may hold.
#[derive(Clone, Copy)]
pub(crate) enum Domain {
    /// Any finite number.
    Any,
    /// Strictly positive.
    Positive,
    /// Zero or more.
    NonNegative,
    /// Whole numbers >= 1 (sample counts).
    Count,
}

fn check_finite(path: &FieldPath, what: &str, v: f64, errs: &mut Vec<Diagnostic>) -> bool {
    if v.is_finite() {
        true
    } else {
        errs.push(Diagnostic::at(
            path,
            format!("{what} must be a finite number, got {v}"),
        ));
        false
    }
}

fn whole_count(path: &FieldPath, what: &str, v: f64, errs: &mut Vec<Diagnostic>) -> Option<u64> {
    if !v.is_finite() || v.fract() != 0.0 {
        errs.push(Diagnostic::at(
            path,
            format!("{what} must be a whole number, got {v}"),
        ));
        return None;
    }
    if v <= 0.0 {
        errs.push(Diagnostic::at(
            path,
            format!("{what} must be at least 1, got {v}"),
        ));
        return None;
    }
    if v > MAX_GRID_POINTS as f64 {
        errs.push(Diagnostic::at(
            path,
            format!("{what} = {v} is more than the {MAX_GRID_POINTS} points a grid may have"),
        ));
        return None;
    }
    Some(v as u64)
}

/// Resolves a raw grid at `path`, checking every value against `domain`.
pub(crate) fn resolve_grid(
    raw: &RawGrid,
    path: &FieldPath,
    domain: Domain,
    ctx: &GridContext,
    errs: &mut Vec<Diagnostic>,
) -> Option<Grid> {
    let before = errs.len();
    let grid = match raw {
        RawGrid::Scalar(v) => {
            check_finite(path, "the value", *v, errs);
            Grid::scalar(normalise_zero(*v))
        }
        RawGrid::List(vs) => {
            if vs.is_empty() {
                errs.push(Diagnostic::at(
                    path,
                    "empty list: a grid needs at least one value",
                ));
                return None;
            }
            for (i, v) in vs.iter().enumerate() {
                check_finite(&path.index(i), "the value", *v, errs);
            }
            let vs: Vec<f64> = vs.iter().map(|v| normalise_zero(*v)).collect();
            let mut sorted: Vec<(u64, usize)> = vs.iter().map(|v| v.to_bits()).zip(0..).collect();
            sorted.sort_unstable();
            for w in sorted.windows(2) {
                if w[0].0 == w[1].0 {
                    let (a, b) = (w[0].1.min(w[1].1), w[0].1.max(w[1].1));
                    errs.push(Diagnostic::at(
                        &path.index(b),
                        format!(
                            "value {} repeats entry [{a}]: every point of a grid must be distinct",
                            vs[b]
                        ),
                    ));
                    break;
                }
            }
            Grid::List(vs)
        }
        RawGrid::Table(t) => {
            let generators: Vec<(&str, &Option<Vec<f64>>)> = vec![
                ("linspace", &t.linspace),
                ("logspace", &t.logspace),
                ("range", &t.range),
                ("uniform", &t.uniform),
                ("log-uniform", &t.log_uniform),
            ];
            let given: Vec<(&str, &Vec<f64>)> = generators
                .iter()
                .filter_map(|(n, v)| v.as_ref().map(|v| (*n, v)))
                .collect();
            let (name, args) = match given.as_slice() {
                [] => {
                    errs.push(Diagnostic::at(
                        path,
                        "a grid table needs one of linspace, logspace, range, uniform, log-uniform",
                    ));
                    return None;
                }
                [one] => *one,
                more => {
                    let names: Vec<&str> = more.iter().map(|(n, _)| *n).collect();
                    errs.push(Diagnostic::at(
                        path,
                        format!(
                            "a grid table takes one generator, got {}",
                            names.join(" and ")
                        ),
                    ));
                    return None;
                }
            };
            let gpath = path.key(name);
            let random = matches!(name, "uniform" | "log-uniform");
            if !random {
                if t.n.is_some() {
                    errs.push(Diagnostic::at(
                        &path.key("n"),
                        format!("`n` belongs to random draws; {name} takes its count in the list"),
                    ));
                }
                if t.seed.is_some() {
                    errs.push(Diagnostic::at(
                        &path.key("seed"),
                        format!("`seed` belongs to random draws; {name} is not random"),
                    ));
                }
            }
            for (i, v) in args.iter().enumerate() {
                check_finite(&gpath.index(i), "the value", *v, errs);
            }
            if errs.len() > before {
                return None;
            }
            let generated = match name {
                "linspace" | "logspace" => {
                    if args.len() != 3 {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!(
                                "{name} needs [start, stop, count], got {} values",
                                args.len()
                            ),
                        ));
                        return None;
                    }
                    let count = whole_count(&gpath.index(2), "the count", args[2], errs)?;
                    let (start, stop) = (args[0], args[1]);
                    if name == "logspace" && (start <= 0.0 || stop <= 0.0) {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!(
                                "logspace bounds are the values themselves and must both be > 0, got [{start}, {stop}]; use linspace for ranges through zero"
                            ),
                        ));
                        return None;
                    }
                    if count == 1 {
                        if start != stop {
                            errs.push(Diagnostic::at(
                                &gpath.index(2),
                                format!("{name} with count 1 would drop stop = {stop}; give a count >= 2 or a scalar"),
                            ));
                            return None;
                        }
                        Grid::scalar(normalise_zero(start))
                    } else if start == stop {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("{name} from {start} to {stop} repeats one value {count} times; use a scalar"),
                        ));
                        return None;
                    } else if name == "linspace" {
                        Grid::Linspace { start, stop, count }
                    } else {
                        Grid::Logspace { start, stop, count }
                    }
                }
                "range" => {
                    if args.len() != 3 {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("range needs [start, stop, step], got {} values", args.len()),
                        ));
                        return None;
                    }
                    let (start, stop, step) = (args[0], args[1], args[2]);
                    if step == 0.0 || (stop - start) * step < 0.0 {
                        errs.push(Diagnostic::at(
                            &gpath.index(2),
                            format!("step {step} never gets from {start} to {stop}"),
                        ));
                        return None;
                    }
                    let steps = ((stop - start) / step + 1e-9).floor();
                    if steps.is_nan() || steps >= MAX_GRID_POINTS as f64 {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("range has more than {MAX_GRID_POINTS} points"),
                        ));
                        return None;
                    }
                    Grid::Range {
                        start,
                        step,
                        count: steps as u64 + 1,
                    }
                }
                _ => {
                    let distribution = if name == "uniform" {
                        Distribution::Uniform
                    } else {
                        Distribution::LogUniform
                    };
                    if args.len() != 2 {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("{name} needs [low, high], got {} values", args.len()),
                        ));
                        return None;
                    }
                    let (low, high) = (args[0], args[1]);
                    if low >= high {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("{name} needs low < high, got [{low}, {high}]"),
                        ));
                        return None;
                    }
                    if distribution == Distribution::LogUniform && low <= 0.0 {
                        errs.push(Diagnostic::at(
                            &gpath,
                            format!("log-uniform bounds must both be > 0, got [{low}, {high}]"),
                        ));
                        return None;
                    }
                    let Some(n) = t.n else {
                        errs.push(Diagnostic::at(
                            path,
                            format!("a random draw needs its number of samples: add n = ... beside {name}"),
                        ));
                        return None;
                    };
                    let count = whole_count(&path.key("n"), "n", n as f64, errs)?;
                    let seed = match (t.seed, ctx.study_seed) {
                        (Some(s), _) => s,
                        (None, Some(s)) => mix64(s ^ fnv1a(ctx.stream.as_bytes())),
                        (None, None) => {
                            errs.push(Diagnostic::at(
                                path,
                                "a random draw needs a seed for reproducibility: add seed = <integer> here, or seed = <integer> under [study]",
                            ));
                            return None;
                        }
                    };
                    Grid::Random {
                        distribution,
                        low,
                        high,
                        count,
                        seed,
                    }
                }
            };
            if let Some(msg) = generated_problem(&generated) {
                errs.push(Diagnostic::at(&gpath, msg));
                return None;
            }
            generated
        }
    };
    if errs.len() > before {
        return None;
    }
    let (lo, hi) = grid.bounds();
    let bad = match domain {
        Domain::Any => None,
        Domain::Positive => (lo <= 0.0).then(|| format!("must be > 0, got {lo}")),
        Domain::NonNegative => (lo < 0.0).then(|| format!("must be >= 0, got {lo}")),
        Domain::Count => {
            if lo < 1.0 {
                Some(format!("must be at least 1, got {lo}"))
            } else if grid.iter().take(1_000_000).any(|v| v.fract() != 0.0) {
                Some("must be whole numbers".to_owned())
            } else {
                None
            }
        }
    };
    let _ = hi;
    if let Some(msg) = bad {
        errs.push(Diagnostic::at(path, msg));
        return None;
    }
    Some(grid)
}

/// Generated grids are enumerated in full up to this many values (for non-finite and repeated values).
const ENUMERATE_CAP: u64 = 1_000_000;

/// Why the values a generator computes are unusable: one that is not finite (the arithmetic on
/// huge ends overflows) or two that are equal (ends too close for the count in floating point;
/// equal values would be the same jobs twice). Grids up to [`ENUMERATE_CAP`] values are checked
/// value by value; larger linspace, logspace and range grids by their spacing against the
/// rounding of their largest value (random draws that large are not checked for repeats).
fn generated_problem(g: &Grid) -> Option<String> {
    let n = g.len();
    let repeated = |i: u64, j: u64| {
        format!(
            "values {i} and {j} of this grid are both {:?}: the ends are too close together for {n} distinct floating-point values; use fewer points or wider ends",
            g.get(i)
        )
    };
    if matches!(g, Grid::List(_)) {
        return None;
    }
    if n <= ENUMERATE_CAP {
        let mut seen: std::collections::HashMap<u64, u64> = std::collections::HashMap::new();
        for i in 0..n {
            let v = g.get(i);
            if !v.is_finite() {
                return Some(format!(
                    "value {i} of this grid is {v}: the ends are too large to compute with; use smaller ends"
                ));
            }
            if let Some(j) = seen.insert(v.to_bits(), i) {
                return Some(repeated(j, i));
            }
        }
        return None;
    }
    // NaN spacing (never from validated ends) counts as too close
    let too_close =
        |spacing: f64, scale: f64| spacing.is_nan() || spacing <= 8.0 * f64::EPSILON * scale;
    match *g {
        Grid::Linspace { start, stop, count } => {
            let d = (count - 1) as f64;
            let scale = start.abs().max(stop.abs());
            if !((start.abs() + stop.abs()) * d).is_finite() {
                Some(
                    "the ends are too large to compute this many values with; use smaller ends"
                        .into(),
                )
            } else if too_close((stop - start).abs() / d, scale) {
                Some(format!("{count} values between {start} and {stop} are closer together than floating point resolves; use fewer points or wider ends"))
            } else {
                None
            }
        }
        Grid::Logspace { start, stop, count } => {
            let (a, b) = (start.ln(), stop.ln());
            let scale = a.abs().max(b.abs()).max(1.0);
            too_close((b - a).abs() / (count - 1) as f64, scale).then(|| {
                format!("{count} values between {start} and {stop} are closer together than floating point resolves; use fewer points or wider ends")
            })
        }
        Grid::Range { start, step, count } => {
            let last = start + step * (count - 1) as f64;
            let scale = start.abs().max(last.abs());
            if !last.is_finite() {
                Some("the values are too large to compute with; use smaller ends".into())
            } else if too_close(step.abs(), scale) {
                Some(format!("step {step} is below the floating-point resolution of values near {scale}; use a larger step"))
            } else {
                None
            }
        }
        Grid::Random { low, high, .. } => (!(high - low).is_finite())
            .then(|| "high - low is too large to compute with; use smaller bounds".to_string()),
        Grid::List(_) => None,
    }
}

/// FNV-1a of bytes: a stable hash for deriving per-field seeds (not for keys).
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_hits_both_ends() {
        let g = Grid::Linspace {
            start: 0.0,
            stop: 1.0,
            count: 11,
        };
        assert_eq!(g.get(0), 0.0);
        assert_eq!(g.get(10), 1.0);
        assert_eq!(g.get(3), 0.3);
        let g = Grid::Linspace {
            start: 0.1,
            stop: 0.5,
            count: 5,
        };
        assert_eq!(
            (1..4).map(|i| g.get(i)).collect::<Vec<_>>(),
            vec![0.2, 0.3, 0.4]
        );
    }

    #[test]
    fn logspace_is_geometric() {
        let g = Grid::Logspace {
            start: 1e-3,
            stop: 1.0,
            count: 4,
        };
        assert_eq!(g.get(0), 1e-3);
        assert_eq!(g.get(3), 1.0);
        assert!((g.get(1) - 1e-2).abs() < 1e-15);
        assert!((g.get(2) - 1e-1).abs() < 1e-14);
    }

    #[test]
    fn random_draws_are_reproducible_and_in_range() {
        let g = Grid::Random {
            distribution: Distribution::LogUniform,
            low: 1e-3,
            high: 10.0,
            count: 1000,
            seed: 7,
        };
        let a: Vec<f64> = g.iter().collect();
        let b: Vec<f64> = g.iter().collect();
        assert_eq!(a, b);
        assert!(a.iter().all(|v| (1e-3..10.0).contains(v)));
        // log-uniform: about a quarter of the draws per decade (4 decades)
        let below_1e2 = a.iter().filter(|v| **v < 1e-2).count();
        assert!((180..320).contains(&below_1e2), "{below_1e2}");
    }
}
