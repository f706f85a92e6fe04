//! The pumpbench control-unit protocol (work in progress: see README.md).
#![no_std]
