//! `producer serve --replay DIR`: the recording whose frames are published instead of the
//! producer's own, read into memory before the first one is published (no disk on the
//! schedule's path), and the pace they are published at.

use shm_types::FrameHeader;
use std::path::PathBuf;
use wam_runtime::recording::{FrameMeta, Indexed, Recording, RecordingError, FRAMES};

/// `--replay`: the recording whose frames are published, and the pace.
#[derive(Debug, Clone)]
pub struct Replay {
    pub dir: PathBuf,
    /// Times the pipeline's rate; `None`: as fast as possible.
    pub rate_scale: Option<f64>,
}

/// One recorded frame: its header as recorded (seq included) and its payload.
pub type RecordedFrame = (FrameHeader, Vec<u8>);

/// Reading the recording failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A file of the recording could not be read or parsed.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recording holds no frame to publish.
    #[error("{}: the recording holds no frames", .dir.display())]
    Empty { dir: PathBuf },
}

/// Every frame of the recording, in its index's order.
pub fn load_replay(r: &Replay) -> Result<Vec<RecordedFrame>, ReplayError> {
    let rec = Recording::open(&r.dir)?;
    let index: Vec<Indexed<FrameMeta>> = rec.index(FRAMES)?;
    let mut payloads = rec.payloads(FRAMES)?;
    let mut out = Vec::with_capacity(index.len());
    for line in &index {
        let mut bytes = Vec::new();
        payloads.read(line, &mut bytes)?;
        out.push((line.meta.header(), bytes));
    }
    if out.is_empty() {
        return Err(ReplayError::Empty { dir: r.dir.clone() });
    }
    Ok(out)
}
