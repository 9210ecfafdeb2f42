//! What `head-worker serve --head NAME` does: the head built from its table (with `--weights` in
//! place of its table's), then its loop, its dock process's (`--dock`), or its loop over the
//! docked view (`dock_at = "hub"`).

use crate::registry::build_head;
use anyhow::anyhow;
use wam_runtime::config::{dock_process_name, head_process_name, DockAt};
use wam_runtime::ServeArgs;

pub fn serve(
    name: &str,
    weights: Option<&std::path::Path>,
    dock: bool,
    args: &ServeArgs,
) -> anyhow::Result<()> {
    let process_name = if dock {
        dock_process_name(name)
    } else {
        head_process_name(name)
    };
    let worker = args.start(&process_name, |cfg| {
        cfg.head(name).and_then(|h| h.cores.clone())
    })?;
    let mut entry = worker
        .cfg
        .head(name)
        .cloned()
        .ok_or_else(|| anyhow!("{} has no [heads.{name}] table", args.config.display()))?;
    if let Some(w) = weights {
        entry
            .table
            .insert("weights".into(), w.display().to_string().into());
    }
    let expected = worker.cfg.head_expected_kv_shape(&entry)?;
    let mut head = build_head(&entry, expected)?;
    if dock {
        crate::dock_process::run_dock(name, head.as_mut(), worker)?;
    } else if entry.dock_at == DockAt::Hub {
        let shape = head.docked_shape().ok_or_else(|| {
            anyhow!(
                "heads.{name}.dock_at = \"hub\": a {} head docks in its own process only (set dock_at = \"head\")",
                head.kind()
            )
        })?;
        let mut at_hub = crate::head::DockedAtHub {
            head: head.as_mut(),
            shape,
        };
        crate::serve::run_head(name, &mut at_hub, worker)?;
    } else {
        crate::serve::run_head(name, head.as_mut(), worker)?;
    }
    Ok(())
}
