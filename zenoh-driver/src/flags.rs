//! Command-line pieces every binary shares beyond the session flags.

use clap::builder::{PossibleValuesParser, TypedValueParser};
use protocol::Pacing;

/// `--timing realtime|lockstep`, parsed into the one [`Pacing`] type, with the two
/// values listed in `--help`.
pub fn pacing_parser() -> impl TypedValueParser<Value = Pacing> {
    PossibleValuesParser::new([Pacing::RealTime.as_str(), Pacing::Lockstep.as_str()])
        .try_map(|s| s.parse::<Pacing>())
}
