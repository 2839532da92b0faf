//! median (in progress)
