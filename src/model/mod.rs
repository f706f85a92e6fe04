//! The paper's physical model of the pump.
pub mod bessel;
pub mod chebyshev;
pub mod constants;
pub mod membrane;
pub mod modes;
pub mod oscillator;
pub mod pneumatics;
pub mod pump;
pub mod quadrature;
pub mod sequence;
pub mod sim;
pub mod summary;
