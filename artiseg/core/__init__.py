"""The method itself: volumes in, parts and motions out; it knows nothing of files, scenes or exports.

The modules follow the data flow: ``grid`` (conventions) -> ``distance`` -> ``poses`` / ``warp`` -> ``likelihood`` +
``mrf`` -> ``estep`` -> ``mstep`` -> ``state`` -> ``engine`` -> ``starts`` -> ``em`` (integration over frames) ->
``fit`` -> ``result``.
"""
