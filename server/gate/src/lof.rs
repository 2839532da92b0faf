//! lof (in progress)
