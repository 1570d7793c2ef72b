//! Rigid-body model of the exoskeleton plus arm (filled by the arm-model work).
