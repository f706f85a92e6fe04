//! pumpbench: model, links, simulated unit, signal chain and recorder for
//! pneumatically actuated peristaltic PDMS micropumps.
pub mod analysis;
pub mod balance;
pub mod cli;
pub mod conformance;
pub mod fit;
pub mod link;
pub mod live;
pub mod model;
pub mod record;
pub mod service;
pub mod signal;
pub mod unit;
