"""The UltraDP console server (FastAPI around the live scan loop); built in later issues.

It imports from :mod:`ultradp`; the library never imports from here."""
