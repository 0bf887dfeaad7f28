"""The service's HTTP surface: one router per concern, each declaring its routes with typed
dependencies (:mod:`service.api.deps`) and response models (:mod:`service.schema`).

=================  ==========================================================  ==========
module             routes                                                      token
=================  ==========================================================  ==========
``health``         ``GET /health``                                             no
                   ``GET /metrics``                                            yes
``results``        ``GET /results``, ``/results/latest``, ``/results/{id}``,  yes
                   ``/frames/latest.png``, ``/focus/latest``
``scan``           ``POST /scan``                                              yes
``config``         ``GET /config``, ``PUT /config``                            yes
``stream``         ``GET /events``                                             yes
                   ``WS /ws/results``                                          its own
``web``            the kiosk page at ``/`` (static files, mounted last)        no
=================  ==========================================================  ==========

:data:`router` holds them all; the HTTP routes behind the token get
:func:`~service.api.deps.require_token` here, once, not per route. A new route goes on its
concern's router (or a new module's, included below), names what it uses as ``CtxDep`` /
``SettingsDep`` parameters and declares its ``response_model``.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends

from . import config, health, results, scan, stream
from .deps import require_token
from .web import mount_kiosk

router = APIRouter()
router.include_router(health.public)
for _module in (health, results, scan, config, stream):
    router.include_router(_module.router, dependencies=[Depends(require_token)])
router.include_router(stream.ws_router)

__all__ = ["mount_kiosk", "router"]
