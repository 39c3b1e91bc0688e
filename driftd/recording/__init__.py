"""The flight recording: the recorder (``recorder``, an observer of the daemon), its MCAP schema (``schema``), the
reader (``reader``), bit-exact replay through the pipeline (``replay``) and the paper-style figures (``report``)."""
