//! Dataset statistics as Fast-WAM and Faster-WAM publish them (`*_dataset_stats.json`, the run's
//! `dataset_stats.json`; docs/design.md §12), and their linear normalizer.
//!
//! The file is nested by field and key: `{"action" | "state": {KEY: {global_{min,max,q01,q99,
//! mean,std}: [width], stepwise_{…}: [[width] per step]}}}`. Released runs have one key,
//! `"default"`; a field whose only key has another name is read from that key too.
//!
//! The normalizer is theirs (`SingleFieldLinearNormalizer`), computed in f32 as their tensors are:
//! - `min/max` and `q01/q99` (and a constant range `"a/b"`): `scale = 2 / range`,
//!   `offset = −1 − scale·min`; a channel whose `range < 1e-4` gets `range := 2` (scale 1) and
//!   `offset = −min`, so that it maps to 0 at its minimum;
//! - `z-score`: `scale = 1 / (std + 1e-8)`, `offset = −mean / (std + 1e-8)`.
//!
//! Normalizing is `x·scale + offset` clamped to ±5; denormalizing `(x − offset) / scale`, with no
//! clamp. Actions use the global statistics, or per horizon step the stepwise ones where the
//! run trained with `use_stepwise_action_norm`; the state always uses the global ones.

use std::path::{Path, PathBuf};

/// Values a normalized input is clamped to.
pub const CLAMP: f32 = 5.0;

/// Reading statistics or building a normalizer from them failed.
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    /// The file could not be read.
    #[error("cannot read statistics {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{path}: not JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A field, key or statistic the normalizer needs is missing or malformed.
    #[error("{path}: {what}")]
    Layout { path: PathBuf, what: String },
    /// A statistic's width is not the model's.
    #[error("{path}: `{entry}` has {found} values, the model's {field} has {expected}")]
    Width {
        path: PathBuf,
        entry: String,
        field: String,
        expected: usize,
        found: usize,
    },
    /// The normalization mode is none of theirs.
    #[error("normalization {0:?}: expected \"min/max\", \"q01/q99\", \"z-score\" or a constant range \"a/b\" (e.g. \"-1/1\")")]
    Mode(String),
}

/// How a field is normalized (their `NormMode`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum NormMode {
    /// `global_min` / `global_max` to [−1, 1] (LIBERO's runs).
    #[default]
    MinMax,
    /// `q01` / `q99` to [−1, 1].
    Q01Q99,
    /// `(x − mean) / std` (RoboTwin's runs).
    ZScore,
    /// A constant range `a/b` to [−1, 1] for every channel.
    Constant(f32, f32),
}

impl NormMode {
    /// Parses their names: `"min/max"`, `"q01/q99"`, `"z-score"` or `"a/b"` with two numbers.
    pub fn parse(s: &str) -> Result<Self, StatsError> {
        match s {
            "min/max" => Ok(Self::MinMax),
            "q01/q99" => Ok(Self::Q01Q99),
            "z-score" => Ok(Self::ZScore),
            other => {
                let parsed = other
                    .split_once('/')
                    .and_then(|(a, b)| Some((a.trim().parse().ok()?, b.trim().parse().ok()?)));
                match parsed {
                    Some((a, b)) => Ok(Self::Constant(a, b)),
                    None => Err(StatsError::Mode(other.to_string())),
                }
            }
        }
    }

    /// Their name of the mode.
    pub fn name(&self) -> String {
        match self {
            Self::MinMax => "min/max".into(),
            Self::Q01Q99 => "q01/q99".into(),
            Self::ZScore => "z-score".into(),
            Self::Constant(a, b) => format!("{a}/{b}"),
        }
    }
}

impl serde::Serialize for NormMode {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

impl<'de> serde::Deserialize<'de> for NormMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Self::parse(&s).map_err(serde::de::Error::custom)
    }
}

/// A statistics file, parsed.
#[derive(Debug, Clone)]
pub struct DatasetStats {
    path: PathBuf,
    json: serde_json::Value,
}

impl DatasetStats {
    pub fn load(path: &Path) -> Result<Self, StatsError> {
        let text = std::fs::read_to_string(path).map_err(|source| StatsError::Read {
            path: path.into(),
            source,
        })?;
        Self::parse(path, &text)
    }

    /// Statistics from `text`, named `path` in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Self, StatsError> {
        let json = serde_json::from_str(text).map_err(|source| StatsError::Json {
            path: path.into(),
            source,
        })?;
        Ok(Self {
            path: path.into(),
            json,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's JSON as it is.
    pub fn json(&self) -> &serde_json::Value {
        &self.json
    }

    fn layout(&self, what: String) -> StatsError {
        StatsError::Layout {
            path: self.path.clone(),
            what,
        }
    }

    /// The key entry of `field` (`"action"` or `"state"`): `"default"`, or the field's only key.
    fn entry(
        &self,
        field: &str,
    ) -> Result<(&str, &serde_json::Map<String, serde_json::Value>), StatsError> {
        let Some(f) = self.json.get(field).and_then(|f| f.as_object()) else {
            let keys: Vec<&String> = self
                .json
                .as_object()
                .map(|o| o.keys().collect())
                .unwrap_or_default();
            return Err(self.layout(format!(
                "no `{field}` entry (its top-level keys: {keys:?}); Fast-WAM's layout is {{\"{field}\": {{\"default\": {{\"global_min\": [...], ...}}}}}}"
            )));
        };
        let (key, v) = match f.get_key_value("default") {
            Some(kv) => kv,
            None if f.len() == 1 => f.iter().next().expect("one key"),
            None => {
                return Err(self.layout(format!(
                    "`{field}` has the keys {:?} and no `default`: which one the model reads is not known",
                    f.keys().collect::<Vec<_>>()
                )))
            }
        };
        let obj = v
            .as_object()
            .ok_or_else(|| self.layout(format!("`{field}.{key}` is not an object")))?;
        Ok((key, obj))
    }

    /// `{field}.{key}.{name}` as `rows` lists of `width` numbers (a global statistic is one row).
    fn statistic(
        &self,
        field: &str,
        name: &str,
        width: usize,
        rows: Option<usize>,
    ) -> Result<Vec<Vec<f32>>, StatsError> {
        let (key, obj) = self.entry(field)?;
        let entry = format!("{field}.{key}.{name}");
        let v = obj.get(name).ok_or_else(|| {
            self.layout(format!(
                "no `{entry}` (the entry holds {:?})",
                obj.keys().collect::<Vec<_>>()
            ))
        })?;
        let list = |v: &serde_json::Value| -> Result<Vec<f32>, StatsError> {
            let a = v
                .as_array()
                .ok_or_else(|| self.layout(format!("`{entry}` is not a list of numbers")))?;
            let xs = a
                .iter()
                .map(|x| x.as_f64().map(|x| x as f32))
                .collect::<Option<Vec<f32>>>()
                .ok_or_else(|| {
                    self.layout(format!("`{entry}` holds a value that is not a number"))
                })?;
            if xs.len() != width {
                return Err(StatsError::Width {
                    path: self.path.clone(),
                    entry: entry.clone(),
                    field: field.into(),
                    expected: width,
                    found: xs.len(),
                });
            }
            Ok(xs)
        };
        match rows {
            None => Ok(vec![list(v)?]),
            Some(n) => {
                let a = v
                    .as_array()
                    .ok_or_else(|| self.layout(format!("`{entry}` is not a list of rows")))?;
                if a.len() < n {
                    return Err(self.layout(format!(
                        "`{entry}` has {} rows, the model needs one per horizon step ({n})",
                        a.len()
                    )));
                }
                a[..n].iter().map(list).collect()
            }
        }
    }

    /// The normalizer of `field` at `width` channels: global statistics, or, with `steps`, the
    /// stepwise ones of the first `steps` horizon steps.
    pub fn normalizer(
        &self,
        field: &str,
        mode: NormMode,
        width: usize,
        steps: Option<usize>,
    ) -> Result<Normalizer, StatsError> {
        let prefix = if steps.is_some() {
            "stepwise_"
        } else {
            "global_"
        };
        let stat = |n: &str| self.statistic(field, &format!("{prefix}{n}"), width, steps);
        let rows = match mode {
            NormMode::ZScore => {
                let (mean, std) = (stat("mean")?, stat("std")?);
                mean.iter().zip(&std).map(|(m, s)| z_score(m, s)).collect()
            }
            NormMode::MinMax | NormMode::Q01Q99 | NormMode::Constant(..) => {
                let (lo, hi) = match mode {
                    NormMode::Q01Q99 => (stat("q01")?, stat("q99")?),
                    NormMode::Constant(a, b) => {
                        // Their constant range still reads `min` for its shape.
                        let n = stat("min")?;
                        let lo = n.iter().map(|r| vec![a; r.len()]).collect();
                        let hi = n.iter().map(|r| vec![b; r.len()]).collect();
                        (lo, hi)
                    }
                    _ => (stat("min")?, stat("max")?),
                };
                lo.iter().zip(&hi).map(|(l, h)| min_max(l, h)).collect()
            }
        };
        Ok(Normalizer { width, rows, mode })
    }
}

/// One row of `(scale, offset)` from a minimum and a maximum, in f32 as their tensors.
fn min_max(lo: &[f32], hi: &[f32]) -> Vec<(f32, f32)> {
    lo.iter()
        .zip(hi)
        .map(|(&lo, &hi)| {
            let range = hi - lo;
            if range < 1e-4 {
                // range := 2 (the output's): scale 2/2.
                (1.0, -lo)
            } else {
                let scale = 2.0 / range;
                (scale, -1.0 - scale * lo)
            }
        })
        .collect()
}

fn z_score(mean: &[f32], std: &[f32]) -> Vec<(f32, f32)> {
    mean.iter()
        .zip(std)
        .map(|(&m, &s)| {
            let d = s + 1e-8;
            (1.0 / d, -m / d)
        })
        .collect()
}

/// A field's linear normalizer: `(scale, offset)` per channel, one row (global) or one per
/// horizon step (stepwise).
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    width: usize,
    rows: Vec<Vec<(f32, f32)>>,
    mode: NormMode,
}

impl Normalizer {
    pub fn width(&self) -> usize {
        self.width
    }

    pub fn mode(&self) -> NormMode {
        self.mode
    }

    /// Whether it holds one row per horizon step.
    pub fn is_stepwise(&self) -> bool {
        self.rows.len() > 1
    }

    fn at(&self, step: usize, channel: usize) -> (f32, f32) {
        self.rows[step.min(self.rows.len() - 1)][channel]
    }

    /// `values` (`[steps, width]` row-major, or one row) normalized in place, clamped to ±5.
    pub fn normalize(&self, values: &mut [f32]) {
        for (i, x) in values.iter_mut().enumerate() {
            let (scale, offset) = self.at(i / self.width, i % self.width);
            *x = (*x * scale + offset).clamp(-CLAMP, CLAMP);
        }
    }

    /// `values` denormalized into `out` (same length), no clamp.
    pub fn denormalize(&self, values: &[f32], out: &mut [f32]) {
        for (i, (x, o)) in values.iter().zip(out.iter_mut()).enumerate() {
            let (scale, offset) = self.at(i / self.width, i % self.width);
            *o = (x - offset) / scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"{
      "action": {"default": {
        "global_min": [-2.0, 0.25], "global_max": [2.0, 0.25005],
        "global_q01": [-1.0, 0.0], "global_q99": [1.0, 1.0],
        "global_mean": [0.5, 0.0], "global_std": [2.0, 0.0],
        "stepwise_min": [[-1.0, 0.0], [0.0, 0.0]], "stepwise_max": [[1.0, 1.0], [4.0, 2.0]],
        "stepwise_mean": [[0, 0], [0, 0]], "stepwise_std": [[1, 1], [1, 1]],
        "stepwise_q01": [[0, 0], [0, 0]], "stepwise_q99": [[1, 1], [1, 1]]
      }},
      "state": {"default": {"global_min": [0.0], "global_max": [10.0],
        "global_mean": [1.0], "global_std": [3.0], "global_q01": [0.0], "global_q99": [1.0]}}
    }"#;

    fn stats() -> DatasetStats {
        DatasetStats::parse(Path::new("stats.json"), FILE).unwrap()
    }

    /// Their formulas, written out in f64 for each mode.
    #[test]
    fn every_mode_matches_the_formulas() {
        let s = stats();
        let mm = s.normalizer("action", NormMode::MinMax, 2, None).unwrap();
        let mut x = [1.0f32, 0.25];
        mm.normalize(&mut x);
        // (1 − (−2))·2/4 − 1 = 0.5; channel 1's range 5e-5 < 1e-4: scale 1, offset −min → 0.
        assert_eq!(x, [0.5, 0.0]);
        let mut back = [0.0; 2];
        mm.denormalize(&x, &mut back);
        assert_eq!(back, [1.0, 0.25]);
        // Clamped to ±5 when normalizing, not when denormalizing.
        let mut far = [100.0f32, 0.25];
        mm.normalize(&mut far);
        assert_eq!(far[0], 5.0);
        mm.denormalize(&[9.0, 0.0], &mut back);
        assert_eq!(back[0], 18.0);

        let q = s.normalizer("action", NormMode::Q01Q99, 2, None).unwrap();
        let mut x = [0.0f32, 0.75];
        q.normalize(&mut x);
        assert_eq!(x, [0.0, 0.5]);

        let z = s.normalizer("action", NormMode::ZScore, 2, None).unwrap();
        let mut x = [4.5f32, 1e-6];
        z.normalize(&mut x);
        let want0 = (4.5 - 0.5) / (2.0 + 1e-8);
        assert!((f64::from(x[0]) - want0).abs() < 1e-6, "{}", x[0]);
        // std 0: 1e-6 / 1e-8 = 100, clamped.
        assert_eq!(x[1], 5.0);

        let c = s
            .normalizer("action", NormMode::parse("-4/4").unwrap(), 2, None)
            .unwrap();
        let mut x = [2.0f32, -4.0];
        c.normalize(&mut x);
        assert_eq!(x, [0.5, -1.0]);
    }

    #[test]
    fn stepwise_rows_follow_the_horizon_step() {
        let n = stats()
            .normalizer("action", NormMode::MinMax, 2, Some(2))
            .unwrap();
        assert!(n.is_stepwise());
        let mut x = [0.0f32, 0.5, 2.0, 1.0];
        n.normalize(&mut x);
        assert_eq!(x, [0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_files_name_the_problem() {
        let s = stats();
        let e = s
            .normalizer("action", NormMode::MinMax, 7, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`action.default.global_min` has 2 values") && e.contains("has 7"),
            "{e}"
        );
        let e = s
            .normalizer("state", NormMode::MinMax, 1, Some(8))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no `state.default.stepwise_min`"), "{e}");
        let e = s
            .normalizer("action", NormMode::MinMax, 2, Some(3))
            .unwrap_err()
            .to_string();
        assert!(e.contains("2 rows") && e.contains("(3)"), "{e}");
        let flat =
            DatasetStats::parse(Path::new("old.json"), r#"{"min": [0], "max": [1]}"#).unwrap();
        let e = flat
            .normalizer("action", NormMode::MinMax, 1, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no `action` entry") && e.contains("\"min\""),
            "{e}"
        );
        assert!(NormMode::parse("minmax")
            .unwrap_err()
            .to_string()
            .contains("z-score"));
        assert_eq!(
            NormMode::parse("-1/1").unwrap(),
            NormMode::Constant(-1.0, 1.0)
        );
    }
}
