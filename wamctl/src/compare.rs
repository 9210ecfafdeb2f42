//! One head's outputs against a reference, frame by frame (by sequence number): what `wamctl
//! replay` reports per head against the recording, and what a run reports per shadow head
//! against the head it shadows.

use anyhow::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use wam_runtime::recording::{f32s, head_stream, Indexed, OutputMeta, Recording};
use wam_runtime::report::ShadowComparison;

/// A head's recorded outputs by frame sequence number.
pub type Outputs = BTreeMap<u64, (OutputMeta, Vec<f32>)>;

/// Head `head`'s outputs in `rec` (`None`: the recording has no such head).
pub fn outputs(rec: &Recording, head: &str) -> Result<Option<Outputs>> {
    let stream = head_stream(head);
    if !rec.has(&stream) {
        return Ok(None);
    }
    let index: Vec<Indexed<OutputMeta>> = rec.index(&stream)?;
    let mut payloads = rec.payloads(&stream)?;
    let mut buf = Vec::new();
    let mut out = BTreeMap::new();
    for line in index {
        payloads.read(&line, &mut buf)?;
        out.insert(line.meta.seq, (line.meta, f32s(&buf)));
    }
    Ok(Some(out))
}

/// One frame's difference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameDiff {
    pub seq: u64,
    pub max_abs: f64,
    /// max|a − b| / max|b|, b the reference (docs/design.md §11's measure).
    pub rel: f64,
}

/// Every frame of a candidate against a reference.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Diff {
    pub compared: u64,
    /// Reference outputs (of the frames compared) the candidate does not have.
    pub missing: u64,
    /// Frames whose status, shape or any value bit differs.
    pub differing: u64,
    pub first_differing: Option<u64>,
    pub max_abs: f64,
    pub max_rel: f64,
    pub frames: Vec<FrameDiff>,
}

/// `candidate` against `reference` over the reference's frames that `include` admits. A frame
/// whose status or shape differs counts with an infinite difference.
pub fn diff(reference: &Outputs, candidate: &Outputs, include: impl Fn(u64) -> bool) -> Diff {
    let mut d = Diff::default();
    for (seq, (rm, rv)) in reference.iter().filter(|(s, _)| include(**s)) {
        let Some((cm, cv)) = candidate.get(seq) else {
            d.missing += 1;
            continue;
        };
        d.compared += 1;
        let same_kind = rm.status == cm.status && rm.shape == cm.shape && rv.len() == cv.len();
        let (max_abs, rel) = if !same_kind {
            (f64::INFINITY, f64::INFINITY)
        } else if rv.iter().zip(cv).all(|(a, b)| a.to_bits() == b.to_bits()) {
            (0.0, 0.0)
        } else {
            let (abs, scale) = rv
                .iter()
                .zip(cv)
                .fold((0.0f64, 0.0f64), |(m, s), (&a, &b)| {
                    let diff = (f64::from(b) - f64::from(a)).abs();
                    let m = if diff.is_nan() {
                        f64::INFINITY
                    } else {
                        m.max(diff)
                    };
                    (m, s.max(f64::from(a).abs()))
                });
            // A difference in a NaN's payload bits alone has no size: count it as the
            // smallest one that is not zero.
            let abs = if abs == 0.0 { f64::MIN_POSITIVE } else { abs };
            (abs, if scale > 0.0 { abs / scale } else { abs })
        };
        if max_abs > 0.0 {
            d.differing += 1;
            d.first_differing.get_or_insert(*seq);
        }
        d.max_abs = d.max_abs.max(max_abs);
        d.max_rel = d.max_rel.max(rel);
        d.frames.push(FrameDiff {
            seq: *seq,
            max_abs,
            rel,
        });
    }
    d
}

/// Every shadow head of a run against the head it shadows, from the run's recording in `dir`;
/// each one's per-frame differences go to `<run_dir>/shadow-NAME.jsonl`.
pub fn shadows(
    dir: &std::path::Path,
    shadow_of: &BTreeMap<String, String>,
    run_dir: &std::path::Path,
) -> Result<Vec<ShadowComparison>> {
    if shadow_of.is_empty() {
        return Ok(Vec::new());
    }
    let rec = Recording::open(dir)?;
    let mut out = Vec::new();
    for (head, of) in shadow_of {
        let reference = outputs(&rec, of)?.unwrap_or_default();
        let candidate = outputs(&rec, head)?.unwrap_or_default();
        let d = diff(&reference, &candidate, |_| true);
        let frames_file = format!("shadow-{head}.jsonl");
        let mut lines = String::new();
        for f in &d.frames {
            lines.push_str(&serde_json::to_string(&finite(f))?);
            lines.push('\n');
        }
        std::fs::write(run_dir.join(&frames_file), lines)?;
        let mut rels: Vec<f64> = d.frames.iter().map(|f| f.rel).collect();
        rels.sort_by(f64::total_cmp);
        out.push(ShadowComparison {
            head: head.clone(),
            shadow_of: of.clone(),
            compared: d.compared,
            missing: d.missing,
            differing: d.differing,
            first_differing: d.first_differing,
            max_abs: cap(d.max_abs),
            max_rel: cap(d.max_rel),
            median_rel: cap(rels.get(rels.len() / 2).copied().unwrap_or(0.0)),
            frames_file,
        });
    }
    Ok(out)
}

/// JSON has no infinity: a status or shape difference is written as `f64::MAX`.
fn cap(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        f64::MAX
    }
}

/// [`FrameDiff`] with its infinities [`cap`]ped, for JSON.
fn finite(f: &FrameDiff) -> FrameDiff {
    FrameDiff {
        seq: f.seq,
        max_abs: cap(f.max_abs),
        rel: cap(f.rel),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::HeadOutputHeader;

    fn outs(values: &[(u64, Vec<f32>)]) -> Outputs {
        values
            .iter()
            .map(|(s, v)| {
                let h = HeadOutputHeader {
                    seq: *s,
                    payload_len: v.len() as u64,
                    ..HeadOutputHeader::default()
                };
                (*s, (OutputMeta::of(&h), v.clone()))
            })
            .collect()
    }

    #[test]
    fn identical_outputs_differ_nowhere_and_a_change_is_sized_and_placed() {
        let a = outs(&[
            (0, vec![1.0, -2.0]),
            (1, vec![0.5, 4.0]),
            (2, vec![3.0, 3.0]),
        ]);
        assert_eq!(diff(&a, &a, |_| true).first_differing, None);
        let b = outs(&[(0, vec![1.0, -2.0]), (1, vec![0.5, 5.0])]);
        let d = diff(&a, &b, |_| true);
        assert_eq!((d.compared, d.missing, d.differing), (2, 1, 1));
        assert_eq!(d.first_differing, Some(1));
        assert_eq!(d.max_abs, 1.0);
        assert_eq!(d.max_rel, 0.25);
        assert_eq!(
            d.frames[1],
            FrameDiff {
                seq: 1,
                max_abs: 1.0,
                rel: 0.25
            }
        );
        // Frames left out are neither compared nor missing.
        let d = diff(&a, &b, |s| s < 2);
        assert_eq!((d.compared, d.missing), (2, 0));
        // Another length is an infinite difference, a NaN too.
        let c = outs(&[(0, vec![1.0]), (1, vec![0.5, f32::NAN])]);
        let d = diff(&a, &c, |s| s < 2);
        assert_eq!(d.differing, 2);
        assert!(d.frames.iter().all(|f| f.max_abs.is_infinite()));
    }
}
