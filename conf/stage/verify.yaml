# Re-run the rows of a ledger (verify.ledger) offline in strict replay; every deterministic metric must be identical.
name: verify
