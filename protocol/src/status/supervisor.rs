//! The supervisor's status and info documents.
