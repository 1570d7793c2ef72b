//! The plant's status and info documents.
