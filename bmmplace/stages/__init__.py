"""One module per command (extract, binarise, build-fim, train-em, match, evaluate): glue that reads
the upstream artifact, calls the rooms below and writes its own artifact through ``schema``."""
