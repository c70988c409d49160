//! Reference trajectories yd(t): closed-form signals and loaded data, sampled on the job's
//! time grid t_i = i dt, i = 0..N-1 (t_0 = 0; N = round(T/dt) + 1 includes both ends).

use std::f64::consts::PI;
use std::sync::Arc;

use crate::error::SampleError;

/// One term a sin(omega t + phase).
#[derive(Clone, Debug, PartialEq)]
pub struct SineTerm {
    /// Amplitude in output units (degrees already converted to radians).
    pub amplitude: f64,
    /// Angular frequency in rad/s.
    pub omega: f64,
    /// Phase in rad.
    pub phase: f64,
}

/// The shape of a reference.
#[derive(Clone, Debug, PartialEq)]
pub enum Signal {
    /// offset + a sin(omega t + phase).
    Sine {
        /// The sine.
        term: SineTerm,
        /// Constant added.
        offset: f64,
    },
    /// offset + sum of sines.
    SumOfSines {
        /// The terms.
        terms: Vec<SineTerm>,
        /// Constant added.
        offset: f64,
    },
    /// `values[k]` on `[breakpoints[k-1], breakpoints[k])` (with `breakpoints[-1]` = 0; the
    /// last value holds to the end). A sample at a breakpoint takes the new value; times are compared
    /// in steps with a tolerance of 1e-9 steps.
    PiecewiseConstant {
        /// Switching times in seconds, strictly increasing, > 0.
        breakpoints: Vec<f64>,
        /// One more value than breakpoints.
        values: Vec<f64>,
    },
    /// c0 + c1 t + c2 t^2 + ... (a ramp is [offset, slope]).
    Polynomial {
        /// Coefficients in ascending powers of t.
        coefficients: Vec<f64>,
    },
    /// Samples loaded from a CSV or .npy file: one column per plant output.
    Data {
        /// The file as written in the study (for messages).
        source: String,
        /// The file's time column, when it had one.
        time: Option<Vec<f64>>,
        /// `columns[j][i]` = output j at sample i.
        columns: Arc<Vec<Vec<f64>>>,
    },
}

/// A named reference.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    /// Name (a label: not part of job keys).
    pub name: String,
    /// For closed-form signals: the plant output (0-based) it drives; every other output
    /// tracks zero. `None` for data, which gives every output a column.
    pub output: Option<usize>,
    /// The signal.
    pub signal: Signal,
}

impl Reference {
    /// Outputs a plant needs to have for this reference: at least `output + 1` for closed-form
    /// signals, exactly the number of columns for data.
    pub fn outputs_needed(&self) -> usize {
        match (&self.signal, self.output) {
            (Signal::Data { columns, .. }, _) => columns.len(),
            (_, Some(o)) => o + 1,
            (_, None) => 1,
        }
    }

    /// Samples of the reference on the grid t_i = i dt (i = 0..n_samples-1), one vector per
    /// plant output (`outputs` of them).
    pub fn sample(
        &self,
        dt: f64,
        n_samples: usize,
        outputs: usize,
    ) -> Result<Vec<Vec<f64>>, SampleError> {
        let needed = self.outputs_needed();
        let fits = match &self.signal {
            Signal::Data { .. } => needed == outputs,
            _ => needed <= outputs,
        };
        if !fits {
            return Err(SampleError::Outputs { needed, outputs });
        }
        if let Signal::Data {
            source,
            time,
            columns,
        } = &self.signal
        {
            let rows = columns.first().map_or(0, Vec::len);
            if rows != n_samples {
                return Err(SampleError::Length {
                    source_file: source.clone(),
                    rows,
                    n_samples,
                    dt,
                });
            }
            if let Some(t) = time {
                check_time_column(source, t, dt)?;
            }
            return Ok(columns.as_ref().clone());
        }
        let mut out = vec![vec![0.0; n_samples]; outputs];
        let ch = self.output.unwrap_or(0);
        for (i, y) in out[ch].iter_mut().enumerate() {
            *y = self.value_at(i, dt);
        }
        Ok(out)
    }

    /// The closed-form value at sample i (data references return 0 here; use `sample`).
    fn value_at(&self, i: usize, dt: f64) -> f64 {
        let t = i as f64 * dt;
        match &self.signal {
            Signal::Sine { term, offset } => offset + sine(term, t),
            Signal::SumOfSines { terms, offset } => {
                offset + terms.iter().map(|s| sine(s, t)).sum::<f64>()
            }
            Signal::PiecewiseConstant {
                breakpoints,
                values,
            } => {
                let steps = i as f64;
                let k = breakpoints
                    .iter()
                    .take_while(|b| steps >= *b / dt - 1e-9)
                    .count();
                values[k]
            }
            Signal::Polynomial { coefficients } => {
                coefficients.iter().rev().fold(0.0, |acc, c| acc * t + c)
            }
            Signal::Data { .. } => 0.0,
        }
    }
}

fn sine(s: &SineTerm, t: f64) -> f64 {
    s.amplitude * (s.omega * t + s.phase).sin()
}

/// Checks that a time column reads t_i = i dt (within a thousandth of a step, so that files
/// written with a few significant digits pass).
pub(crate) fn check_time_column(source: &str, t: &[f64], dt: f64) -> Result<(), SampleError> {
    for (row, &found) in t.iter().enumerate() {
        let expected = row as f64 * dt;
        if found.is_nan() || (found - expected).abs() > 1e-3 * dt {
            return Err(SampleError::TimeColumn {
                source_file: source.to_owned(),
                row,
                found,
                expected,
                dt,
            });
        }
    }
    Ok(())
}

/// Degrees to radians.
pub(crate) fn deg(v: f64) -> f64 {
    v * PI / 180.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_wave_of_paper_e4() {
        let r = Reference {
            name: "square".into(),
            output: Some(0),
            signal: Signal::PiecewiseConstant {
                breakpoints: vec![0.4, 0.8, 1.2, 1.6],
                values: vec![0.0, 1.0, 0.0, 1.0, 0.0],
            },
        };
        let y = r.sample(0.01, 201, 1).unwrap().remove(0);
        assert_eq!(y.len(), 201);
        assert_eq!(y[39], 0.0);
        assert_eq!(y[40], 1.0); // t = 0.4 exactly takes the new value
        assert_eq!(y[79], 1.0);
        assert_eq!(y[80], 0.0);
        assert_eq!(y[120], 1.0);
        assert_eq!(y[160], 0.0);
        assert_eq!(y[200], 0.0);
        assert_eq!(y.iter().filter(|v| **v == 1.0).count(), 80);
    }

    #[test]
    fn sine_on_the_grid_and_other_outputs_zero() {
        let r = Reference {
            name: "s".into(),
            output: Some(1),
            signal: Signal::Sine {
                term: SineTerm {
                    amplitude: deg(30.0),
                    omega: 2.0 * PI,
                    phase: 0.0,
                },
                offset: 0.0,
            },
        };
        let y = r.sample(0.02, 51, 2).unwrap();
        assert!(y[0].iter().all(|v| *v == 0.0));
        assert!((y[1][0]).abs() < 1e-15);
        assert!((y[1][12] - deg(30.0) * (2.0 * PI * 0.24).sin()).abs() < 1e-15);
        assert!(matches!(
            r.sample(0.02, 51, 1),
            Err(SampleError::Outputs {
                needed: 2,
                outputs: 1
            })
        ));
    }

    #[test]
    fn polynomial_uses_ascending_powers() {
        let r = Reference {
            name: "p".into(),
            output: None,
            signal: Signal::Polynomial {
                coefficients: vec![1.0, 2.0, 3.0],
            },
        };
        let y = r.sample(0.5, 3, 1).unwrap().remove(0);
        assert_eq!(y, vec![1.0, 1.0 + 1.0 + 0.75, 1.0 + 2.0 + 3.0]);
    }
}
