//! The agent's status and info documents.
