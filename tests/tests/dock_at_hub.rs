//! `[heads.NAME] dock_at = "hub"`: the head's docking runs in a dock process beside the hub, which
//! publishes only the fused K̃, Ṽ; the head computes the rest from them. Its outputs are the same,
//! bit for bit, as the same head docking the whole cache itself.

use wam_tests::{describe, tiny_pipeline, Scratch};

#[test]
fn docking_at_the_hub_gives_the_outputs_of_docking_in_the_head() {
    const FRAMES: u64 = 12;
    let s = Scratch::new("dock-at-hub");
    let head = |name: &str, kind: &str, at: &str| {
        format!(
            "[heads.{name}]\nkind = \"{kind}\"\npreset = \"tiny\"\nseed = 3\ndock_at = \"{at}\"\n"
        )
    };
    for kv_dtype in ["f32", "bf16"] {
        // Each kind built on the docking interface, once docking itself and once at the hub.
        // The released readout too: Lite KV-Fusion over the tiny hub's own 2 x 12 heads.
        let lite = "readout = \"lite_kv_fusion\"\nhead_dim = 12\n";
        let heads = format!(
            "{}{}{}{lite}{}{lite}{}{}{}{}",
            head("own", "action", "head"),
            head("at_hub", "action", "hub"),
            head("lite_own", "action", "head"),
            head("lite_at_hub", "action", "hub"),
            head("progress_own", "progress", "head"),
            head("progress_at_hub", "progress", "hub"),
            head("affordance_own", "affordance", "head"),
            head("affordance_at_hub", "affordance", "hub"),
        );
        let text = tiny_pipeline("lossless", FRAMES, 20.0, &heads)
            .replace("source = \"synthetic\"", "source = \"model\"")
            .replace(
                "delivery = \"lossless\"",
                &format!("delivery = \"lossless\"\nkv_dtype = \"{kv_dtype}\""),
            );
        let config = s.config(&text);
        let out = s.wamctl_run(&config, &[]);
        assert!(out.status.success(), "{kv_dtype}: {}", describe(&out));
        let lines = s.outputs("outputs.jsonl");
        let of = |h: &str| -> Vec<(u64, String, serde_json::Value)> {
            lines
                .iter()
                .filter(|l| l["head"] == h)
                .map(|l| {
                    (
                        l["seq"].as_u64().unwrap(),
                        l["status"].to_string(),
                        l["values"].clone(),
                    )
                })
                .collect()
        };
        let (own, at_hub) = (of("own"), of("at_hub"));
        assert_eq!(own.len() as u64, FRAMES, "{kv_dtype}: {}", describe(&out));
        assert_eq!(own, at_hub, "{kv_dtype}: the outputs differ");
        let lite = of("lite_own");
        assert_eq!(lite.len() as u64, FRAMES, "lite {kv_dtype}");
        assert_eq!(
            lite,
            of("lite_at_hub"),
            "lite {kv_dtype}: the outputs differ"
        );
        assert_ne!(lite, own, "the Lite readout is another head");
        for kind in ["progress", "affordance"] {
            let own = of(&format!("{kind}_own"));
            assert_eq!(own.len() as u64, FRAMES, "{kind} {kv_dtype}");
            assert_eq!(
                own,
                of(&format!("{kind}_at_hub")),
                "{kind} {kv_dtype}: the outputs differ"
            );
        }
        assert!(own.iter().all(|(_, st, _)| st == "\"ok\""), "{own:?}");
        let summary = s.summary();
        // The head read its docked view, not the cache: fewer bytes, its own transport hop.
        assert_eq!(
            summary["hops"]["docked.transport[at_hub]"]["count"], FRAMES,
            "{summary}"
        );
        assert_eq!(
            summary["hops"]["dock.compute[at_hub]"]["count"], FRAMES,
            "{summary}"
        );
        let read = |h: &str| {
            lines.iter().find(|l| l["head"] == h).unwrap()["kv_bytes_read"]
                .as_u64()
                .unwrap()
        };
        assert!(
            read("at_hub") < read("own") || kv_dtype == "bf16",
            "{} vs {}",
            read("at_hub"),
            read("own")
        );
    }
}
