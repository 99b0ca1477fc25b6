//! One module per subcommand.

pub mod apply;
pub mod bench;
pub mod conformance;
pub mod inspect;
pub mod reencode;
pub mod validate;
pub mod view;
