//! exo-data
