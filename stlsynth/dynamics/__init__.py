"""Dynamics plugins: the protocol (:mod:`.base`) and the name registry (:mod:`.registry`)."""
