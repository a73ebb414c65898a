"""What an output folder made from a session holds, as far as the tools that read outputs (the
catalogue) and the one that writes them (reprocess) must agree."""

#: the record a reprocess run writes in each session's output folder (what ran, with what, how it went)
RECORD = "reprocess.json"
