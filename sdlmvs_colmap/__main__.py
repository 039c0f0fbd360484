from sdlmvs_colmap.cli import main

raise SystemExit(main())
