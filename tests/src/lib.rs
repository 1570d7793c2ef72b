//! Integration tests and in-process scenarios (issue 3 onwards).
