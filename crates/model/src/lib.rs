//! The paper's physical model of the pump (docs/MODEL.md): the line pressures by adiabatic
//! efflux through the throttle, each membrane as a clamped Kelvin–Voigt plate solved by its
//! Bessel eigen-expansion with an exact exponential integrator per mode, contact with the
//! channel bottom, routing to the ports, the pump presets and their config file.
//!
//! The bottom layer of the workspace: no I/O, no async, no clock (callers pass the time),
//! and no dependency on any other pumpbench crate.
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
