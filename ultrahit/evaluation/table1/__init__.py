"""Table I: every method x subject x start x motion closed loop (:mod:`.run`), the report folder
on disk (:mod:`.folder`) and the Markdown/PNG report (:mod:`.report`)."""
