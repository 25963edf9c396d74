//! The maths behind `epersist analyze`, by concept.

pub mod cart;
pub mod closed_loop;
pub mod linear;
