from mdb.cli import main

raise SystemExit(main())
