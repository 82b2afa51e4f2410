from smlib.cli import main

raise SystemExit(main())
