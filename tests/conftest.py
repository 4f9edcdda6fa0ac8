import hybrid_ppl

hybrid_ppl.enable_x64()
