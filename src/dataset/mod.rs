//! Datasets: readers for real sequences and the synthetic street generator.

pub mod synthetic;
