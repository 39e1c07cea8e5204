"""The paper's Section 4 as commands: ``eval`` (performance and noise tests, video), ``compare`` (the
heads trained through ``ncpdoom up``, a report) and ``explain`` (NCP neuron potentials, Table 4)."""
