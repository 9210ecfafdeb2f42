//! Nothing is allocated per frame on the heads' hot path: after three warm-up frames, 100 frames
//! through every kind's `forward` (action, mot, progress, affordance, checksum; from an f32 and
//! from a bf16 cache, on two threads) allocate nothing of their own, on any thread: a counting
//! global allocator sees every allocation of this test binary (rayon's own machinery, under
//! load, is allowed the few of [`RAYON_UNDER_LOAD`]).
//!
//! The serve loop enters rayon's pool once a frame (`kernels::on_pool`, from the thread that owns
//! the iceoryx2 ports, which cannot move to a worker): rayon queues that job on its injector,
//! whose queue (crossbeam's) allocates one block of 63 slots every 63 jobs. That is the one
//! allocation left, a block every 63 frames; the second half of the test bounds it.

use shm_types::{KvBuffer, KvCacheView, KvDtype, KvHeader, KvShape};
use wam_runtime::alloc_count::CountingAllocator;
use wam_runtime::config::HeadEntry;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator::new();

/// Allocations of rayon's own machinery over 100 frames when the machine is loaded: its
/// work-stealing deques and crossbeam's epoch garbage bags allocate as threads steal from each
/// other (0 on an idle machine; 2 to 4 in the action head measured beside a CI build). The
/// heads' own code allocates nothing: one allocation a frame would show as 100.
const RAYON_UNDER_LOAD: u64 = 10;

/// The tiny preset's hub shape (2 layers, 2 x 12, a 1 x 2 x 2 grid, 4 context rows).
fn tiny_hub() -> KvShape {
    KvShape::wan(2, [1, 2, 2], (2, 12), (4, 16)).unwrap()
}

fn entry(kind: &str) -> HeadEntry {
    let preset = if kind == "checksum" {
        ""
    } else {
        "preset = \"tiny\"\nthreads = 2\n"
    };
    let text = format!("[heads.{kind}]\nkind = \"{kind}\"\n{preset}");
    let text = format!(
        "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 3\n[frames]\nlatent_size = [1, 4, 4]\n{text}"
    );
    let cfg =
        wam_runtime::PipelineConfig::parse(&text, std::path::Path::new("no_alloc.toml")).unwrap();
    cfg.head(kind).unwrap().clone()
}

#[test]
fn no_head_allocates_per_frame() {
    GLOBAL.assert_counts();
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build_global();
    let shape = tiny_hub();
    let mut rng = checkpoint::Seeded::new(5).rng("kv");
    let values: Vec<f32> = (0..shape.layout().total_len())
        .map(|_| rng.next_normal() as f32)
        .collect();
    for kind in ["action", "mot", "progress", "affordance", "checksum"] {
        let e = entry(kind);
        let mut head = head_worker::registry::build_head(&e, shape).unwrap();
        let mut out = vec![0.0f32; head.output_len()];
        for dtype in KvDtype::ALL {
            let payload = KvBuffer::from_f32(dtype, &values);
            let mut header = KvHeader::default();
            header.write_shape(&shape, dtype);
            header.kv_source = 1;
            let mut run = |seq: u64, out: &mut [f32]| {
                header.seq = seq;
                let view = KvCacheView::new(&header, shape.layout(), payload.values()).unwrap();
                head.forward(&view, out).unwrap();
            };
            // The hot path itself, inside the pool: nothing.
            let allocations = kernels::on_pool(|| {
                for seq in 0..3 {
                    run(seq, &mut out);
                }
                let before = GLOBAL.allocations();
                for seq in 3..103 {
                    run(seq, &mut out);
                }
                GLOBAL.allocations() - before
            });
            assert!(
                allocations <= RAYON_UNDER_LOAD,
                "{kind} head, {dtype} cache: {allocations} allocations over 100 frames"
            );
            // Entering the pool once a frame, as the serve loop does: rayon's injector blocks.
            let before = GLOBAL.allocations();
            for seq in 103..203 {
                let out = &mut out[..];
                kernels::on_pool(|| run(seq, out));
            }
            let allocations = GLOBAL.allocations() - before;
            assert!(
                allocations <= 100u64.div_ceil(63) + 1 + RAYON_UNDER_LOAD,
                "{kind} head, {dtype} cache: {allocations} allocations over 100 frames entered one by one"
            );
        }
    }
}
