from mpcflight.cli import main

raise SystemExit(main())
