"""The virtual studio: motion capture import, retargeting to the character, and the clip library."""
