//! The raw serde form of a study file: what the TOML says, before validation.
//!
//! Every table denies unknown keys. Almost every field is optional here, so that
//! [`crate::validate`] can report *all* missing or misplaced keys with field paths, instead of
//! serde stopping at the first.

use std::fmt;

use serde::de::{self, value::MapAccessDeserializer, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;

/// The whole file.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawStudy {
    pub study: Option<RawHeader>,
    pub sampling: Option<RawSampling>,
    pub plants: Option<Vec<RawPlant>>,
    pub references: Option<Vec<RawReference>>,
    pub laws: Option<Vec<RawLaw>>,
    pub run: Option<RawRun>,
    pub perturbation: Option<RawPerturbation>,
    pub output: Option<RawOutput>,
}

/// `[study]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawHeader {
    pub name: Option<String>,
    pub description: Option<String>,
    pub seed: Option<u64>,
    pub kernel: Option<KernelName>,
}

/// `kernel = ...`.
#[derive(Debug, Deserialize, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum KernelName {
    Auto,
    Dense,
    StateSpace,
    Fft,
}

/// `[sampling]` and the sampling keys of a plant.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawSampling {
    pub dt: Option<RawGrid>,
    pub horizon: Option<RawGrid>,
    pub samples: Option<RawGrid>,
}

/// `plants = "..."`.
#[derive(Debug, Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum PlantKindName {
    Continuous,
    Discrete,
    TransferFunction,
    SecondOrder,
    Markov,
}

/// One `[[plants]]` entry (all kinds share one flat table; validation checks which keys
/// belong to the chosen kind).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawPlant {
    pub name: Option<String>,
    pub kind: Option<PlantKindName>,
    #[serde(rename = "A")]
    pub a: Option<RawMatrix>,
    #[serde(rename = "B")]
    pub b: Option<RawMatrix>,
    #[serde(rename = "C")]
    pub c: Option<RawMatrix>,
    #[serde(rename = "D")]
    pub d: Option<RawMatrix>,
    #[serde(rename = "Ad")]
    pub ad: Option<RawMatrix>,
    #[serde(rename = "Bd")]
    pub bd: Option<RawMatrix>,
    pub num: Option<Vec<f64>>,
    pub den: Option<Vec<f64>>,
    pub kappa: Option<RawGrid>,
    pub w0: Option<RawGrid>,
    pub delta: Option<RawGrid>,
    pub markov: Option<Vec<f64>>,
    pub path: Option<String>,
    pub inputs: Option<u64>,
    pub x0: Option<Vec<f64>>,
    pub dt: Option<RawGrid>,
    pub horizon: Option<RawGrid>,
    pub samples: Option<RawGrid>,
    pub scale: Option<OneOrMany<RawScale>>,
}

/// `scale = { matrix = "B", by = ... }`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawScale {
    pub matrix: Option<String>,
    pub by: Option<RawGrid>,
}

/// `kind = ...` of a reference.
#[derive(Debug, Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum ReferenceKindName {
    Sine,
    SumOfSines,
    PiecewiseConstant,
    Polynomial,
    Ramp,
    Csv,
    Npy,
}

/// One `[[references]]` entry.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawReference {
    pub name: Option<String>,
    pub kind: Option<ReferenceKindName>,
    pub output: Option<u64>,
    pub amplitude: Option<RawQuantity>,
    pub frequency: Option<RawQuantity>,
    pub phase: Option<RawQuantity>,
    pub offset: Option<RawQuantity>,
    pub terms: Option<Vec<RawSineTerm>>,
    pub breakpoints: Option<Vec<f64>>,
    pub values: Option<Vec<RawQuantity>>,
    pub coefficients: Option<Vec<f64>>,
    pub slope: Option<f64>,
    pub path: Option<String>,
}

/// One term of a sum of sines.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawSineTerm {
    pub amplitude: Option<RawQuantity>,
    pub frequency: Option<RawQuantity>,
    pub phase: Option<RawQuantity>,
}

/// `law = ...`.
#[derive(Debug, Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum LawName {
    Fast,
    OpenLoopDifference,
    PType,
    PdType,
}

/// One `[[laws]]` entry.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawLaw {
    pub law: Option<LawName>,
    pub label: Option<String>,
    pub gains: Option<RawGains>,
    pub zip: Option<Vec<Vec<String>>>,
    pub constraints: Option<Vec<String>>,
}

/// `[laws.gains]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawGains {
    pub lp1: Option<RawGrid>,
    pub ld1: Option<RawGrid>,
    pub lp2: Option<RawGrid>,
    pub ld2: Option<RawGrid>,
    pub lp: Option<RawGrid>,
    pub ld: Option<RawGrid>,
}

/// `[run]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawRun {
    pub max_trials: Option<i64>,
    pub tolerance: Option<f64>,
    pub tolerance_norm: Option<RawP>,
    pub divergence: Option<f64>,
    pub norms: Option<Vec<RawP>>,
    pub lambdas: Option<Vec<f64>>,
    pub e0: Option<E0Name>,
    pub lead: Option<RawLead>,
    pub initial_input: Option<OneOrMany<f64>>,
    pub stop_on_tolerance: Option<bool>,
}

/// `e0 = ...`.
#[derive(Debug, Deserialize, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum E0Name {
    E1,
    Zero,
}

/// `[perturbation]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawPerturbation {
    pub x0_sigma: Option<f64>,
    pub noise_sigma: Option<f64>,
    pub replicates: Option<i64>,
    pub seed: Option<u64>,
}

/// `record = ...`.
#[derive(Debug, Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum RecordName {
    Summary,
    Curves,
    Signals,
}

/// `[output]`.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawOutput {
    pub dir: Option<String>,
    pub record: Option<RecordName>,
    pub signal_trials: Option<Vec<i64>>,
}

/// A grid of values: a number, a list, or a table naming a generator.
#[derive(Debug, Clone)]
pub(crate) enum RawGrid {
    Scalar(f64),
    List(Vec<f64>),
    Table(RawGridTable),
}

/// `{ linspace = [...] }` and friends.
#[derive(Debug, Deserialize, Clone, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawGridTable {
    pub linspace: Option<Vec<f64>>,
    pub logspace: Option<Vec<f64>>,
    pub range: Option<Vec<f64>>,
    pub uniform: Option<Vec<f64>>,
    #[serde(rename = "log-uniform")]
    pub log_uniform: Option<Vec<f64>>,
    pub n: Option<i64>,
    pub seed: Option<u64>,
}

impl<'de> Deserialize<'de> for RawGrid {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawGrid;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number, a list of numbers, or a table such as { linspace = [start, stop, count] }")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<RawGrid, E> {
                Ok(RawGrid::Scalar(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<RawGrid, E> {
                Ok(RawGrid::Scalar(v as f64))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<RawGrid, E> {
                Ok(RawGrid::Scalar(v))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<RawGrid, A::Error> {
                let mut out = Vec::new();
                while let Some(x) = seq.next_element::<f64>()? {
                    out.push(x);
                }
                Ok(RawGrid::List(out))
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<RawGrid, A::Error> {
                RawGridTable::deserialize(MapAccessDeserializer::new(map)).map(RawGrid::Table)
            }
        }
        d.deserialize_any(V)
    }
}

/// A matrix: a number (1 x 1) or a list of rows.
#[derive(Debug, Clone)]
pub(crate) struct RawMatrix(pub Vec<Vec<f64>>);

impl<'de> Deserialize<'de> for RawMatrix {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawMatrix;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a matrix as a list of rows, e.g. [[1, 0], [0, 1]] (a plain number means a 1 x 1 matrix)")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<RawMatrix, E> {
                Ok(RawMatrix(vec![vec![v as f64]]))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<RawMatrix, E> {
                Ok(RawMatrix(vec![vec![v as f64]]))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<RawMatrix, E> {
                Ok(RawMatrix(vec![vec![v]]))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<RawMatrix, A::Error> {
                let mut rows = Vec::new();
                while let Some(row) = seq.next_element::<MatrixRow>()? {
                    rows.push(row.0);
                }
                Ok(RawMatrix(rows))
            }
        }
        d.deserialize_any(V)
    }
}

struct MatrixRow(Vec<f64>);

impl<'de> Deserialize<'de> for MatrixRow {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = MatrixRow;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a matrix row (a list of numbers); write a matrix as a list of rows, e.g. B = [[0], [1]] for a column")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<MatrixRow, A::Error> {
                let mut out = Vec::new();
                while let Some(x) = seq.next_element::<f64>()? {
                    out.push(x);
                }
                Ok(MatrixRow(out))
            }
        }
        d.deserialize_seq(V)
    }
}

/// A number or a number with a unit, e.g. `"30 deg"`, `"1 Hz"`, `"5 rad/s"`.
#[derive(Debug, Clone)]
pub(crate) enum RawQuantity {
    Number(f64),
    Text(String),
}

impl<'de> Deserialize<'de> for RawQuantity {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawQuantity;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number or a number with a unit such as \"30 deg\" or \"1 Hz\"")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<RawQuantity, E> {
                Ok(RawQuantity::Number(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<RawQuantity, E> {
                Ok(RawQuantity::Number(v as f64))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<RawQuantity, E> {
                Ok(RawQuantity::Number(v))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<RawQuantity, E> {
                Ok(RawQuantity::Text(v.to_owned()))
            }
        }
        d.deserialize_any(V)
    }
}

/// A p value of a norm: a number >= 1 or `"inf"`.
#[derive(Debug, Clone)]
pub(crate) enum RawP {
    Number(f64),
    Text(String),
}

impl<'de> Deserialize<'de> for RawP {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawP;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a norm exponent p >= 1 or \"inf\"")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<RawP, E> {
                Ok(RawP::Number(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<RawP, E> {
                Ok(RawP::Number(v as f64))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<RawP, E> {
                Ok(RawP::Number(v))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<RawP, E> {
                Ok(RawP::Text(v.to_owned()))
            }
        }
        d.deserialize_any(V)
    }
}

/// `lead = "auto"` or a number of samples.
#[derive(Debug, Clone)]
pub(crate) enum RawLead {
    Number(i64),
    Text(String),
}

impl<'de> Deserialize<'de> for RawLead {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawLead;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("\"auto\" or a whole number of samples")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<RawLead, E> {
                Ok(RawLead::Number(v))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<RawLead, E> {
                i64::try_from(v)
                    .map(RawLead::Number)
                    .map_err(|_| E::custom("lead is far too large"))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<RawLead, E> {
                Ok(RawLead::Text(v.to_owned()))
            }
        }
        d.deserialize_any(V)
    }
}

/// A single value or a list of values.
#[derive(Debug, Clone)]
pub(crate) enum OneOrMany<T> {
    One(T),
    Many(Vec<T>),
}

impl<T> OneOrMany<T> {
    /// The values as a list (and whether they were written as a list).
    pub fn into_vec(self) -> (Vec<T>, bool) {
        match self {
            OneOrMany::One(t) => (vec![t], false),
            OneOrMany::Many(v) => (v, true),
        }
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for OneOrMany<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> Visitor<'de> for V<T> {
            type Value = OneOrMany<T>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a value or a list of values")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
                T::deserialize(de::value::I64Deserializer::new(v)).map(OneOrMany::One)
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
                T::deserialize(de::value::U64Deserializer::new(v)).map(OneOrMany::One)
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
                T::deserialize(de::value::F64Deserializer::new(v)).map(OneOrMany::One)
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
                T::deserialize(de::value::StrDeserializer::new(v)).map(OneOrMany::One)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some(x) = seq.next_element::<T>()? {
                    out.push(x);
                }
                Ok(OneOrMany::Many(out))
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
                T::deserialize(MapAccessDeserializer::new(map)).map(OneOrMany::One)
            }
        }
        d.deserialize_any(V(std::marker::PhantomData))
    }
}
