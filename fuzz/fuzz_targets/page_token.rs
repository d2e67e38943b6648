//! Arbitrary scope and token strings -> `PageTokens::decode`: never panics, and only a token
//! this key issued for this scope decodes (an issued one round-trips).
#![no_main]

use handmodel::api::page_token::PageTokens;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: (&str, &str, &str)| {
    let (scope, token, payload) = input;
    let tokens = PageTokens::new([7; 32]);
    if let Ok(decoded) = tokens.decode(scope, token) {
        // Accepting an arbitrary string would mean a forged tag; the fuzzer cannot forge
        // HMAC-SHA256, so an Ok here is only possible for a re-encoded genuine token.
        assert_eq!(tokens.encode(scope, &decoded), token, "accepted a non-canonical token");
    }
    let issued = tokens.encode(scope, payload);
    assert_eq!(tokens.decode(scope, &issued).ok().as_deref(), Some(payload));
    let other = format!("{scope}\u{0}x");
    assert!(tokens.decode(&other, &issued).is_err());
});
