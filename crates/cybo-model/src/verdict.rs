//! Verdicts, diagnostics and the feedback record F_t (§III-C, §III-D) as
//! domain types, with conversions to and from the wire types.
//! (Written with issue 5.)
