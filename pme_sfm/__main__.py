from pme_sfm.cli import main

raise SystemExit(main())
