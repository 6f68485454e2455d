"""``python -m sb3_latent.peers``: one d3rlpy peer run (:func:`sb3_latent.peers.cli.main`)."""

import sys

from sb3_latent.peers.cli import main

sys.exit(main())
