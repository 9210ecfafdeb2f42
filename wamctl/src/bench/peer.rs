//! `wamctl bench peer`: our side of the comparison with PyTorch. `bench/peer_torch.py` (the
//! PyTorch peer) times the same stages in PyTorch and reads this suite's one JSON line.

use super::harness::time;
use anyhow::Result;
use models::wan::WanHub;
use models::Precision;
use shm_types::{KvBuffer, KvDtype};

/// The stages `bench/peer_torch.py` times in PyTorch, ours, in f32, bf16 and int8: the paper-width
/// block (prompt K/V cached), the whole action head (fast docking + 10 steps) and the released
/// head on the paper cache. One JSON line of medians in ms, for the peer script to read.
pub(super) fn run(threads: usize) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    let mut res = serde_json::Map::new();
    let case = head_worker::paper::PaperCase::new();
    let released_cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion docking (docs/design.md §5.2), and the released Faster-WAM's readout
    // (the preset's, docs/design.md §13).
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..released_cfg.clone()
    };
    let (kv, view) = (case.kv, case.view(KvDtype::Bf16));
    for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
        let mut paper = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
        paper.num_layers = 1;
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut hub = WanHub::load(&mut w, &paper, [1, 14, 28], 128, threads)?;
        let mut prompt = hub.prepare_prompt([2; 32], vec![0.1; 128 * paper.text_dim])?;
        let mut kvbuf = KvBuffer::zeros(KvDtype::Bf16, hub.layout().total_len());
        let latent: Vec<f32> = (0..48 * 14 * 28).map(|i| (i as f32 * 0.01).sin()).collect();
        let proprio = vec![0.1; paper.proprio_dim];
        hub.forward(&latent, &proprio, &mut prompt, kvbuf.values_mut())?;
        let t = time(2, 7, || {
            kernels::on_pool(|| hub.run_full_block(0, &prompt, kvbuf.values_mut()))
        });
        res.insert(format!("block {precision}"), t.median_ms.into());
        drop(hub);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), kv, threads)?;
        let noise = vec![0.1; cfg.horizon * cfg.action_dim];
        let mut actions = vec![0.0; cfg.horizon * cfg.action_dim];
        let t = time(2, 7, || head.run(&view, &noise, &mut actions));
        res.insert(format!("action head {precision}"), t.median_ms.into());
        drop(head);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut released = ActionHead::load(&mut w, released_cfg.clone(), kv, threads)?;
        let t = time(2, 7, || released.run(&view, &noise, &mut actions));
        res.insert(format!("released head {precision}"), t.median_ms.into());
    }
    println!("{}", serde_json::Value::Object(res));
    Ok(())
}
