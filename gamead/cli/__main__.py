from gamead.cli import main

raise SystemExit(main())
