"""Small models of the real openpi classes, built on this machine: random-weight tiny ones (tests,
benchmarks, ``policy:tiny``) and the trained model organism (its config, transforms and checkpoints), with
the parts both need that openpi would otherwise download (a local tokenizer, a locally fitted FAST codec)."""
