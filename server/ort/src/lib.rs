//! exogate-ort
