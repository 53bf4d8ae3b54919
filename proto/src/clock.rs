//! A camera host's clock reading, the reply to a query on `<cams>/<camera>/clock`: the host
//! clock (ns since the Unix epoch, the clock its capture stamps come from) when it answered,
//! as decimal text, so `z_get` shows it as it is.
//!
//! The fusion server queries every camera host's clock and, from the time the query went out
//! and the reply came back, measures how far the host's clock is from its own and the round
//! trip (as NTP does), which tells a clock that is off from frames that are slow to arrive.

/// Why a reply is no clock reading.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClockReadingError {
    #[error("a clock reading is decimal text of ns since the Unix epoch, not {0:?}")]
    NotANumber(String),
    #[error("a clock reading of {0} ns is before 2001: no host clock reads that")]
    Implausible(u64),
}

/// Readings before this (2001-09-09) are no set clock: a host that booted without a clock
/// reads 1970 plus its uptime.
pub const EARLIEST_NS: u64 = 1_000_000_000_000_000_000;

/// The reply's payload for a host clock reading `now_ns`.
pub fn encode_clock_reading(now_ns: u64) -> String {
    now_ns.to_string()
}

/// The host clock reading of a reply's payload.
pub fn decode_clock_reading(payload: &[u8]) -> Result<u64, ClockReadingError> {
    let shown = || String::from_utf8_lossy(&payload[..payload.len().min(40)]).into_owned();
    let text = std::str::from_utf8(payload).map_err(|_| ClockReadingError::NotANumber(shown()))?;
    let now_ns: u64 = text
        .trim()
        .parse()
        .map_err(|_| ClockReadingError::NotANumber(shown()))?;
    if now_ns < EARLIEST_NS {
        return Err(ClockReadingError::Implausible(now_ns));
    }
    Ok(now_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readings_round_trip_and_anything_else_is_refused() {
        let now = 1_798_117_848_799_021_401;
        assert_eq!(
            decode_clock_reading(encode_clock_reading(now).as_bytes()),
            Ok(now)
        );
        assert_eq!(decode_clock_reading(b" 1798117848799021401\n"), Ok(now));
        for bad in [
            &b""[..],
            b"soon",
            b"-5",
            b"1.5e18",
            b"18446744073709551616",
            &[0xff, 0xfe],
        ] {
            assert!(
                matches!(
                    decode_clock_reading(bad),
                    Err(ClockReadingError::NotANumber(_))
                ),
                "{bad:?}"
            );
        }
        assert_eq!(
            decode_clock_reading(b"12345"),
            Err(ClockReadingError::Implausible(12_345))
        );
    }
}
