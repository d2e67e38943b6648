//! The error every parse of a request field returns.

/// A request field that failed validation: which field, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct FieldError {
    pub field: String,
    pub reason: String,
    /// Machine-readable reason for `google.rpc.ErrorInfo`.
    pub code: &'static str,
}

impl FieldError {
    pub fn new(field: impl Into<String>, code: &'static str, reason: impl Into<String>) -> FieldError {
        FieldError {
            field: field.into(),
            reason: reason.into(),
            code,
        }
    }

    /// The same error under a longer path, e.g. `spec.` + `hand_length_m`.
    pub fn within(mut self, prefix: &str) -> FieldError {
        self.field = format!("{prefix}{}", self.field);
        self
    }
}
