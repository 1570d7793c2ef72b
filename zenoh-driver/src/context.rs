//! One way to say what a zenoh call was doing when it failed. zenoh's errors are boxed
//! and say nothing of the key or the step; every binary wraps them with this instead of
//! a closure of its own.

use thiserror::Error;

/// A zenoh failure with what was being done (`declaring the publisher rehabexos/J1/command`).
#[derive(Debug, Error)]
#[error("{what}: {source}")]
pub struct ZenohError {
    pub what: String,
    #[source]
    pub source: zenoh::Error,
}

/// `.context_zenoh("what")` on a zenoh result.
pub trait ZenohContext<T> {
    fn context_zenoh(self, what: impl Into<String>) -> Result<T, ZenohError>;
}

impl<T> ZenohContext<T> for zenoh::Result<T> {
    fn context_zenoh(self, what: impl Into<String>) -> Result<T, ZenohError> {
        self.map_err(|source| ZenohError {
            what: what.into(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_error_says_what_was_being_done_and_why() {
        let failed: zenoh::Result<()> = Err("no route".into());
        let err = failed.context_zenoh("declaring the publisher a/b").err();
        assert_eq!(
            err.map(|e| e.to_string()).as_deref(),
            Some("declaring the publisher a/b: no route")
        );
    }
}
