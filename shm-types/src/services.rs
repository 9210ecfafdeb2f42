//! Service names under a namespace (docs/design.md §2).
//!
//! | service | payload |
//! |---|---|
//! | `<ns>/frames` | [`crate::FrameHeader`] + `[u8]` |
//! | `<ns>/kv` | [`crate::KvHeader`] + `[f32]` |
//! | `<ns>/heads/<name>/out` | [`crate::HeadOutputHeader`] + `[f32]` |
//! | `<ns>/heads/<name>/docked` | [`crate::KvHeader`] + `[f32]`: a head's fused K̃, Ṽ (`dock_at = "hub"`) |
//! | `<ns>/text/requests` | [`crate::prompt::PromptRequest`] + `[u8]`: hub → text encoder |
//! | `<ns>/text/embeddings` | [`crate::prompt::PromptEmbeddingHeader`] + `[f32]`: text encoder → hub |
//! | `<ns>/hub/receive` | an event only: the hub's threads among themselves |
//!
//! Each has an event service of the same name plus `/ready` for wake-ups.

/// A namespace or head name that iceoryx2 (or a file name in the run directory) cannot carry.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "invalid {what} {value:?}: use 1 to {max} characters from A-Z a-z 0-9 '_' '-' '.' (and not only dots)"
)]
pub struct ServiceNameError {
    pub what: &'static str,
    pub value: String,
    pub max: usize,
}

fn check_name(what: &'static str, value: &str, max: usize) -> Result<(), ServiceNameError> {
    let ok = !value.is_empty()
        && value.len() <= max
        && value.chars().any(|c| c != '.')
        && value
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(ServiceNameError {
            what,
            value: value.to_string(),
            max,
        })
    }
}

/// Checks a docked head's name (it becomes part of a service name and of file names).
pub fn check_head_name(name: &str) -> Result<(), ServiceNameError> {
    check_name("head name", name, 48)
}

/// The names of every service of one pipeline.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    ns: String,
}

impl ServiceNames {
    pub fn new(namespace: &str) -> Result<Self, ServiceNameError> {
        check_name("namespace", namespace, 64)?;
        Ok(Self {
            ns: namespace.to_string(),
        })
    }

    pub fn namespace(&self) -> &str {
        &self.ns
    }

    pub fn frames(&self) -> String {
        format!("{}/frames", self.ns)
    }

    pub fn kv(&self) -> String {
        format!("{}/kv", self.ns)
    }

    pub fn head_out(&self, head: &str) -> String {
        format!("{}/heads/{head}/out", self.ns)
    }

    /// The docked view of head `head` (`[heads.NAME] dock_at = "hub"`): its fused K̃ and Ṽ,
    /// published by its dock process beside the hub, read by the head.
    pub fn head_docked(&self, head: &str) -> String {
        format!("{}/heads/{head}/docked", self.ns)
    }

    /// Where two processes of head `head` agree on a takeover (`wamctl head swap`).
    pub fn head_swap(&self, head: &str) -> String {
        format!("{}/heads/{head}/swap", self.ns)
    }

    /// Exists while an external producer's sink is up: the pipeline takes frames from outside
    /// (its event service `<ns>/pipeline/ready` is what a client waits for).
    pub fn external_ready(&self) -> String {
        format!("{}/pipeline", self.ns)
    }

    /// Prompts the hub asks the text encoder for (`[text_encoder]`).
    pub fn text_requests(&self) -> String {
        format!("{}/text/requests", self.ns)
    }

    /// The text encoder's answers: one prompt's text context each.
    pub fn text_embeddings(&self) -> String {
        format!("{}/text/embeddings", self.ns)
    }

    /// The hub's own: its compute thread pulls its receive thread out of its wait on the
    /// frames' event through this event (`hub_worker::receive`).
    pub fn hub_receive(&self) -> String {
        format!("{}/hub/receive", self.ns)
    }

    /// The event service that wakes the readers of `service`.
    pub fn ready(service: &str) -> String {
        format!("{service}/ready")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_design() {
        let n = ServiceNames::new("wam").unwrap();
        assert_eq!(n.frames(), "wam/frames");
        assert_eq!(n.kv(), "wam/kv");
        assert_eq!(n.head_out("action"), "wam/heads/action/out");
        assert_eq!(ServiceNames::ready(&n.kv()), "wam/kv/ready");
    }

    #[test]
    fn bad_names_are_refused() {
        assert!(ServiceNames::new("").is_err());
        assert!(ServiceNames::new("a/b").is_err());
        assert!(ServiceNames::new("..").is_err());
        assert!(ServiceNames::new("test-17_a.b").is_ok());
        let e = check_head_name("my head").unwrap_err();
        assert!(e.to_string().contains("\"my head\""), "{e}");
    }
}
