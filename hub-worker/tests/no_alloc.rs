//! Nothing is allocated per frame on the hub's hot path: after three warm-up frames, 100 frames
//! through the frame checks and `KvEngine::fill` (the prompt's cached context looked up, the model's forward, every
//! layer's K and V and the context stored into the sample), for the synthetic source and the
//! tiny model, into an f32 and a bf16 cache, on two threads, allocate nothing of their own on any
//! thread (rayon's machinery under load may make a few, as in head-worker's test). The
//! loop runs inside rayon's pool: entering it from outside costs rayon's injector one block every
//! 63 entries (see head-worker's `no_alloc` test).

use hub_worker::engine::{load_model, KvEngine};
use shm_types::{FrameHeader, KvDtype};
use std::mem::MaybeUninit;
use wam_runtime::alloc_count::CountingAllocator;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator::new();

#[test]
fn the_hub_allocates_nothing_per_frame() {
    GLOBAL.assert_counts();
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build_global();
    let text = "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n[heads.c]\nkind = \"checksum\"\n";
    let cfg =
        wam_runtime::PipelineConfig::parse(text, std::path::Path::new("no_alloc.toml")).unwrap();
    let layout = cfg.hub_kv_shape().unwrap().layout();
    let latent: Vec<f32> = (0..4 * 16).map(|i| (i as f32 * 0.3).sin()).collect();
    // SAFETY: viewing initialized f32s as bytes is always valid.
    let bytes =
        unsafe { std::slice::from_raw_parts(latent.as_ptr().cast::<u8>(), latent.len() * 4) };
    let mut frame = FrameHeader::default();
    frame.set_prompt("pick up the bowl");
    frame.proprio_len = 3;
    frame.shape = [4, 1, 4, 4];
    frame.ndim = 4;
    frame.payload_bytes = bytes.len() as u64;
    let spec = hub_worker::frame::FrameSpec {
        latent: cfg.latent_shape(),
        proprio_dim: 3,
        image: None,
    };
    for (source, mut engine) in [
        ("synthetic", KvEngine::Synthetic),
        (
            "model",
            KvEngine::Model(Box::new(load_model(&cfg, 2).unwrap())),
        ),
    ] {
        for dtype in KvDtype::ALL {
            let mut sample = vec![MaybeUninit::<f32>::new(0.0); dtype.words(layout.total_len())];
            let allocations = kernels::on_pool(|| {
                let mut fill = |seq: u64| {
                    frame.seq = seq;
                    // The serve loop's checks first, as it runs them.
                    spec.check(&frame, bytes.len()).unwrap();
                    spec.check_values(&frame, &latent).unwrap();
                    engine
                        .fill(&frame, bytes, &mut sample, dtype, layout.total_len())
                        .unwrap();
                };
                for seq in 0..3 {
                    fill(seq);
                }
                let before = GLOBAL.allocations();
                for seq in 3..103 {
                    fill(seq);
                }
                GLOBAL.allocations() - before
            });
            // rayon's own machinery under load (head-worker's `no_alloc` test): at most 10.
            assert!(
                allocations <= 10,
                "{source} hub, {dtype} cache: {allocations} allocations over 100 frames"
            );
        }
    }
}
