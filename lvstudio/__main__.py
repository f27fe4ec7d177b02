from lvstudio.cli import main

raise SystemExit(main())
