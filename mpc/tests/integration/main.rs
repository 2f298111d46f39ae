//! The MPC's integration tests in one binary: each module is one part of spec §9.
mod common;

mod closed_loop;
mod hbs;
mod solver;
