//! The object-centric workspace state W_t (§III-B) as domain types, with
//! conversions to and from `cybo_proto::v1::WorkspaceState`.
//! (Written with issue 5.)
