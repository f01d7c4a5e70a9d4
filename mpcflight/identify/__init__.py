"""`mpcflight identify`: the companion's vehicle model fitted from flight logs (docs/identify.md)."""
