//! Shadow heads (`[heads.NAME] shadow_of = "OTHER"`): docked beside OTHER on the same cache,
//! their outputs recorded and compared with OTHER's frame by frame, never sent to the producer.

use wam_tests::{describe, tiny_pipeline, Scratch};

#[test]
fn a_shadow_with_other_weights_differs_one_with_the_same_is_identical_and_neither_reaches_the_producer(
) {
    let s = Scratch::new("shadow");
    let heads = r#"
[heads.act]
kind = "action"
preset = "tiny"

[heads.other]
kind = "action"
preset = "tiny"
seed = 7
shadow_of = "act"

[heads.same]
kind = "action"
preset = "tiny"
shadow_of = "act"
"#;
    let text = tiny_pipeline("lossless", 8, 40.0, heads)
        .replace("source = \"synthetic\"", "source = \"model\"");
    let out = s.wamctl_run(&s.config(&text), &[]);
    let report = describe(&out);
    assert!(out.status.success(), "{report}");
    let summary = s.summary();
    let shadows = summary["shadows"]
        .as_array()
        .expect("shadows in the summary");
    assert_eq!(shadows.len(), 2, "{summary}");
    let by = |name: &str| shadows.iter().find(|x| x["head"] == name).unwrap();
    let other = by("other");
    assert_eq!(other["shadow_of"], "act");
    assert_eq!(other["compared"], 8);
    assert_eq!(other["differing"], 8);
    assert!(other["max_rel"].as_f64().unwrap() > 1e-3, "{other}");
    let same = by("same");
    assert_eq!(same["compared"], 8);
    assert_eq!(same["differing"], 0);
    assert_eq!(same["max_abs"], 0.0);
    assert!(
        report.contains("shadow other of act: 8 of 8 frames differ"),
        "{report}"
    );
    assert!(
        report.contains("shadow same of act: identical over 8 frames"),
        "{report}"
    );
    // Per frame, one line each.
    let lines = std::fs::read_to_string(s.run_dir().join("shadow-other.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 8);
    // Both shadows docked and computed every frame; only `act` answered the producer.
    for h in ["other", "same"] {
        assert_eq!(summary["hops"][format!("head.compute[{h}]")]["count"], 8);
        assert!(
            summary["hops"].get(format!("e2e[{h}]")).is_none(),
            "{summary}"
        );
    }
    assert_eq!(summary["hops"]["e2e[act]"]["count"], 8);
    let produced = s.outputs("outputs.jsonl");
    assert_eq!(produced.len(), 8);
    assert!(produced.iter().all(|l| l["head"] == "act"));
}

#[test]
fn a_shadow_of_an_unknown_head_is_refused_naming_the_key() {
    let s = Scratch::new("shadow-bad");
    let heads =
        "[heads.a]\nkind = \"checksum\"\n\n[heads.b]\nkind = \"checksum\"\nshadow_of = \"nope\"\n";
    let out = s.wamctl_run(&s.config(&tiny_pipeline("lossless", 2, 40.0, heads)), &[]);
    let text = describe(&out);
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("heads.b.shadow_of"), "{text}");
    assert!(
        text.contains("\"nope\" is not a head of this pipeline"),
        "{text}"
    );
}
