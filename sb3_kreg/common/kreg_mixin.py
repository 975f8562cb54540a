"""What every KReg algorithm shares, whatever its SB3 parent: the prior, λ, the critic loss, save and load.

:class:`KRegMixin` holds the regularizer's arguments and their checks, builds the regularizer of either space
(``kreg_space="weights"``: θᴷ, :class:`~sb3_kreg.KnowledgeRegularizer`; ``"actions"``: πᴷ,
:class:`~sb3_kreg.common.action_prior.ActionPrior`) once the networks exist, and saves and loads it in its own
zip entries, read back with ``weights_only=True``. The TD3 family (:class:`~sb3_kreg.common.kreg_base.KRegBase`)
and :class:`~sb3_kreg.KRegSAC` put it before their SB3 parent and write their own ``train()``.
"""

from __future__ import annotations

import io
import math
import pathlib
import zipfile
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.save_util import load_from_zip_file, open_path
from stable_baselines3.common.type_aliases import GymEnv, TensorDict
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_kreg.common.action_prior import ActionPrior, load_action_prior, prior_actor_from_saved
from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.common.keep_prior import KEEP_PRIOR_KEYS, KeepPriorMixin
from sb3_kreg.common.losses import Penalty, kreg_penalty
from sb3_kreg.common.model_zip import ModelZip, read_model_zip
from sb3_kreg.common.prior import check_prior_fits, load_prior
from sb3_kreg.common.regularizer import (
    KnowledgeRegularizer,
    KRegCoef,
    kreg_coef_positive_somewhere,
    make_kreg_coef_schedule,
)
from sb3_kreg.fast.adam import set_adam_kernel_
from sb3_kreg.registry import controller_name

CRITIC_LOSSES = ("huber", "mse")
#: The training steps: ``"fast"`` (the default) computes ``"exact"``'s update, SB3's own, with less work.
STEPS = ("fast", "exact")
PRECISIONS = ("float32", "bf16")
#: Where the regularizer acts: on the actor's weights (the paper's) or on its actions.
KREG_SPACES = ("weights", "actions")
#: λ when ``kreg_coef`` is not given and a prior is: the paper's best value. Without a prior λ defaults to 0.
DEFAULT_KREG_COEF = 0.1
#: The zip entry that holds θᴷ (by actor parameter name). Not a ``.pth`` file: stock SB3 loads every ``.pth``
#: entry of a zip into an attribute of that name, and ignores other entries, so stock SB3 opens our zips.
THETA_K_ENTRY = "kreg_theta_k.pt"
#: The zip entry of an action-space prior saved as weights: ``{"spec": PriorActor.spec, "state": weights}``,
#: and for Dict observations ``"observation_keys"``, in the order its network concatenates them.
ACTION_PRIOR_ENTRY = "kreg_action_prior.pt"

SelfKRegMixin = TypeVar("SelfKRegMixin", bound="KRegMixin")


def check_step(step: object, precision: object) -> None:
    """
    Refuse a step that cannot run.

    :param step: ``"fast"`` or ``"exact"``
    :param precision: ``"float32"`` or ``"bf16"`` (only the fast step has bf16)
    """
    if not isinstance(step, str) or step not in STEPS:
        raise ValueError(f"step must be one of {STEPS}, got {step!r}")
    if step == "exact" and precision != "float32":
        raise ValueError(f"step='exact' runs SB3's float32 step; it cannot use precision={precision!r}")


class KRegMixin(KeepPriorMixin):
    """
    The prior and the regularizer's arguments, for a KReg algorithm placed before its SB3 parent.

    Not for direct use: a subclass's ``__init__`` calls its SB3 parent's with ``_init_setup_model=False``,
    then :meth:`_init_kreg`, then ``_setup_model``, which calls :meth:`_setup_prior` once the actor exists.
    """

    #: The class's name in :data:`~sb3_kreg.ALGOS`, saved with the model as ``kreg_algo``.
    algo_name: ClassVar[str]
    actor: Any
    critic: Any
    #: ``"fast"`` or ``"exact"`` (see :data:`STEPS`).
    step: str

    def _settle_step(self) -> None:
        """In ``_setup_model``: check the step (a loaded zip's, or the one ``load`` was given)."""
        check_step(self.step, getattr(self, "precision", "float32"))

    def _choose_adam_kernels(self) -> None:
        """
        Fused Adam for ``step="fast"``, PyTorch's default (stock SB3's) for ``"exact"``, unless
        ``optimizer_kwargs`` chose a kernel. Called once the optimizers exist, and again after an optimizer's
        state was loaded (which restores the kernel choice it was saved with).
        """
        optimizer_kwargs = self.policy.optimizer_kwargs
        if "fused" not in optimizer_kwargs and "foreach" not in optimizer_kwargs:
            for optimizer in (self.actor.optimizer, self.critic.optimizer):
                set_adam_kernel_(optimizer, fused=self.step == "fast")

    def _init_kreg(
        self,
        prior: Any,
        kreg_coef: KRegCoef | None,
        critic_loss: str,
        huber_delta: float,
        init_from_prior: bool,
        step: str,
        precision: str,
        kreg_space: str = "weights",
    ) -> None:
        """Validate and set the regularizer's arguments (see the subclasses' ``:param:`` entries)."""
        if critic_loss not in CRITIC_LOSSES:
            raise ValueError(f"critic_loss must be one of {CRITIC_LOSSES}, got {critic_loss!r}")
        if isinstance(huber_delta, bool) or not isinstance(huber_delta, (int, float)) or not huber_delta > 0:
            raise ValueError(f"huber_delta must be a float > 0, got {huber_delta!r}")
        if not isinstance(init_from_prior, bool):
            raise TypeError(f"init_from_prior must be a bool, got {init_from_prior!r}")
        if init_from_prior and prior is None:
            raise ValueError("init_from_prior=True needs a prior")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        check_step(step, precision)
        if kreg_space not in KREG_SPACES:
            raise ValueError(f"kreg_space must be one of {KREG_SPACES}, got {kreg_space!r}")
        self.kreg_algo = self.algo_name
        if kreg_coef is None:
            # SB3's drop-in: ``KRegDDPG("MlpPolicy", env)`` is DDPG with the Huber critic; a prior turns λ on.
            kreg_coef = DEFAULT_KREG_COEF if prior is not None else 0.0
        self.kreg_coef = kreg_coef
        self.kreg_coef_schedule = make_kreg_coef_schedule(kreg_coef)
        self.critic_loss = critic_loss
        self.huber_delta = float(huber_delta)
        self.init_from_prior = init_from_prior
        self.step = step
        self.precision = precision
        self.kreg_space = kreg_space
        self.kreg: KnowledgeRegularizer | None = None
        self.action_prior: ActionPrior | None = None
        if kreg_space == "weights":
            # The prior as given (a path, a model, ...): used once in _setup_model, never saved.
            self._prior_source: Any = load_prior(prior) if prior is not None else None
            # Plain provenance saved with the model: file name and hash of θᴷ (None: no prior).
            self.prior_info: dict[str, str] | None = self._prior_source.info if self._prior_source is not None else None
        else:
            # Read in _setup_model, against the model's spaces and device.
            self._prior_source = prior
            self.prior_info = None

    def _setup_prior(self) -> None:
        """Build the regularizer once the actor exists (called by the subclass's ``_setup_model``)."""
        # Rebuilt here, not only in __init__, so that ``KRegDDPG.load(path, kreg_coef=...)`` takes effect
        # (SB3 rebuilds its learning-rate schedule the same way).
        self.kreg_coef_schedule = make_kreg_coef_schedule(self.kreg_coef)
        kreg_space = getattr(self, "kreg_space", "weights")  # models saved before kreg_space: weights
        self.kreg_space = kreg_space
        self.action_prior = getattr(self, "action_prior", None)
        if kreg_space == "actions":
            if self._prior_source is not None and self.init_from_prior:
                self._init_actor_from(self._prior_source)
            if self._prior_source is not None:
                self.action_prior = load_action_prior(
                    self._prior_source, self.observation_space, self.action_space, self.device
                )
                self.prior_info = self.action_prior.info
                self._prior_source = None
            # else: loading a saved model; load() restores πᴷ (or asks for it) right after this.
        elif self._prior_source is not None:
            theta_k = check_prior_fits(self._prior_source, self.actor, self.observation_space, self.action_space)
            self.kreg = KnowledgeRegularizer(theta_k, list(theta_k)).to(self.device)
            self._prior_source = None
            if self.init_from_prior:
                self._copy_into_actor(theta_k)
        elif self.prior_info is not None:
            # Loading a saved model: θᴷ is copied in from its state dict right after this.
            self.kreg = KnowledgeRegularizer.like(self.actor).to(self.device)
        if (
            self.kreg is None
            and self.action_prior is None
            and self.prior_info is None
            and kreg_coef_positive_somewhere(self.kreg_coef_schedule)
        ):
            raise ValueError(
                f"kreg_coef={self.kreg_coef!r} needs a prior: pass prior=... or kreg_coef=0 to train without one"
            )
        self._setup_keep_prior()

    def _copy_into_actor(self, theta_k: Mapping[str, th.Tensor]) -> None:
        """``init_from_prior``: the actor (and its target, if the algorithm has one) start at θᴷ."""
        with th.no_grad():
            for name, param in self.actor.named_parameters():
                param.copy_(theta_k[name])
        self._copy_actor_to_target()

    def _init_actor_from(self, source: Any) -> None:
        """``init_from_prior`` with an action-space prior: copy its weights, which must fit the actor."""
        needs = (
            "init_from_prior=True with kreg_space='actions' copies the prior's weights into the actor, so the "
            "prior must be an actor of the same architecture"
        )
        named = controller_name(source)
        if named is not None or (callable(source) and not isinstance(source, nn.Module)):
            what = f"the controller {named!r}" if named is not None else f"a callable ({type(source).__name__})"
            raise ValueError(f"{needs}: got {what}, which has no weights (set init_from_prior=False)")
        try:
            theta_k = check_prior_fits(load_prior(source), self.actor, self.observation_space, self.action_space)
        except (ValueError, TypeError) as error:  # a missing file stays FileNotFoundError, naming the file
            raise ValueError(f"{needs}: {error}") from None
        self._copy_into_actor(theta_k)

    def _copy_actor_to_target(self) -> None:
        """After ``init_from_prior``: the target actor (if the algorithm has one) starts at θᴷ too."""

    def _kreg_penalty(
        self, observations: th.Tensor, actions: th.Tensor, kreg_coef: float, weights: bool = True
    ) -> Penalty | None:
        """
        The regularizer's term of the actor's loss, in autograd (:func:`~sb3_kreg.common.losses.kreg_penalty`):
        Eq. (5)'s ``λ Σ(θ − θᴷ)²`` (``kreg_space="weights"``) or ``λ · E_s ‖π_θ(s) − πᴷ(s)‖²`` (``"actions"``).

        :param observations: the replay batch's observations
        :param actions: the actor's (deterministic) actions for them, differentiable
        :param kreg_coef: λ
        :param weights: include a weight-space prior (False: the fast steps, which add its gradient directly)
        :return: the term, its value and the distance to the prior (``term`` is None when λ = 0: only logged);
            None without a prior
        """
        kreg = self.kreg if weights else None
        params = list(self.actor.parameters()) if kreg is not None else []
        penalty = kreg_penalty(kreg, self.action_prior, params, observations, actions, kreg_coef)
        if penalty is not None:
            self._check_finite("kreg loss", penalty.value)
        return penalty

    def _check_finite(self, quantity: str, value: float) -> None:
        """Raise :class:`NonFiniteError` for a NaN or infinite loss: called before the optimizer step."""
        if not math.isfinite(value):
            raise NonFiniteError(quantity, value, self._n_updates, self.num_timesteps)

    def _record_kreg(self, kreg_coef: float, kreg_losses: list[float], distances: list[float]) -> None:
        """Log λ and, where there is a prior, the regularizer's loss and the distance to the prior."""
        self.logger.record("train/kreg_coef", kreg_coef)
        if kreg_losses:
            distance_key = "train/prior_action_distance" if self.kreg_space == "actions" else "train/prior_distance"
            self.logger.record("train/kreg_loss", sum(kreg_losses) / len(kreg_losses))
            self.logger.record(distance_key, sum(distances) / len(distances))

    def set_parameters(
        self,
        load_path_or_dict: str | TensorDict,
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        theta_k = action_saved = None
        where = "the loaded parameters"
        if not isinstance(load_path_or_dict, dict):
            zipped = read_model_zip(load_path_or_dict)  # every member capped, read once
            where = zipped.where
            _, theta_k, action_saved = read_kreg_entries(zipped, device)
            _, params, _ = load_from_zip_file(zipped.as_file(), device=device, load_data=False)
            load_path_or_dict = params
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        if theta_k is not None:
            self._set_theta_k(theta_k, where)
        if action_saved is not None:
            self._set_action_prior_weights(action_saved, where)
        self._choose_adam_kernels()

    def _set_theta_k(self, theta_k: Mapping[str, th.Tensor], where: str = "the loaded model") -> None:
        """
        Copy a saved θᴷ (by actor parameter name) into the regularizer.

        :param theta_k: θᴷ, as :func:`read_kreg_entries` checked it (names to dense, finite float tensors)
        :param where: what to name in errors (the file)
        :raises ValueError: naming the member and the first parameter missing, extra or of another shape
        """
        if self.kreg is None:
            self.kreg = KnowledgeRegularizer.like(self.actor).to(self.device)
        entry = f"{where}: {THETA_K_ENTRY}"
        params = dict(self.actor.named_parameters())
        for name in self.kreg.param_names:
            expected = tuple(params[name].shape)
            if name not in theta_k:
                raise ValueError(f"{entry} has no tensor for the actor's parameter {name!r} (shape {expected})")
            if tuple(theta_k[name].shape) != expected:
                raise ValueError(
                    f"{entry}: parameter {name!r} has shape {tuple(theta_k[name].shape)}, expected the actor's "
                    f"{expected}"
                )
        extra = [name for name in theta_k if name not in params]
        if extra:
            raise ValueError(f"{entry} has a tensor {extra[0]!r} for no parameter of the actor ({list(params)})")
        self.kreg.load_state_dict(
            {f"theta_k_{index}": theta_k[name] for index, name in enumerate(self.kreg.param_names)}
        )

    def _set_action_prior_weights(self, saved: object, where: str) -> None:
        """
        Rebuild a saved action-space prior network.

        :param saved: what the member holds (read with ``weights_only``)
        :param where: what to name in errors (the file)
        :raises ValueError: naming the member, if it is not a network of the spaces of this model
        """
        entry = f"{where}: {ACTION_PRIOR_ENTRY}"
        if not isinstance(saved, Mapping) or not isinstance(saved.get("state", {}), Mapping):
            got = type(saved.get("state")).__name__ if isinstance(saved, Mapping) else type(saved).__name__
            raise ValueError(f"{entry} holds a {got}, expected a mapping with 'spec' and a state dict 'state'")
        try:
            network = prior_actor_from_saved(saved, entry)
        except (TypeError, KeyError, IndexError, RuntimeError) as error:  # a spec or state of other types/shapes
            raise ValueError(f"{entry} is not a saved prior network ({type(error).__name__}: {error})") from None
        source = self.prior_info["source"] if self.prior_info else "saved action prior"
        prior = ActionPrior(source, self.action_space, network=network)  # type: ignore[arg-type]  # a Box (checked)
        keys = saved.get("observation_keys") if isinstance(saved, Mapping) else None
        if keys is not None:  # checked against the model's keys by load_action_prior (ActionPrior.fit)
            if not isinstance(keys, list) or not all(isinstance(key, str) for key in keys):
                raise ValueError(f"{where}: {ACTION_PRIOR_ENTRY}: observation_keys {keys!r} is not a list of keys")
            prior.observation_keys = tuple(keys)
        try:
            self.action_prior = load_action_prior(prior, self.observation_space, self.action_space, self.device)
        except ValueError as error:  # e.g. a network of image observations saved before such were refused
            raise ValueError(
                f"{where}: the saved action prior cannot be used ({error}); re-supply it, "
                f"{type(self).__name__}.load(path, prior=...)"
            ) from None

    def _stock_policy_class(self) -> type[nn.Module] | None:
        """Hook: the SB3 class to save this model's policy class as (None: as it is)."""
        return None

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model as SB3 does, in a zip that stock SB3 can load too.

        θᴷ goes in its own zip entry (``kreg_theta_k.pt``), an action-space prior network in another
        (``kreg_action_prior.pt``); stock SB3 ignores both. A callable prior is not saved: it is re-supplied
        to ``load(path, prior=...)``. The policy class is saved under SB3's name.

        :param path: path to the file (or a file-like) where to save the model
        :param exclude: names of parameters that should be excluded in addition to the default ones
        :param include: names of parameters that might be excluded but should be included anyway
        """
        buffer = io.BytesIO()
        policy_class, stock = self.policy_class, self._stock_policy_class()
        if stock is not None:
            self.policy_class = stock  # type: ignore[assignment]
        try:
            super().save(buffer, exclude=exclude, include=include)
        finally:
            self.policy_class = policy_class
        entries: dict[str, object] = {}
        if self.kreg is not None:
            entries[THETA_K_ENTRY] = {name: t.detach().cpu() for name, t in self.kreg.prior_state_dict().items()}
        if self.action_prior is not None and self.action_prior.network is not None:
            network = self.action_prior.network
            saved: dict[str, object] = {
                "spec": network.spec,
                "state": {name: t.detach().cpu() for name, t in network.state_dict().items()},
            }
            if self.action_prior.observation_keys is not None:  # the order its network concatenates them in
                saved["observation_keys"] = list(self.action_prior.observation_keys)
            entries[ACTION_PRIOR_ENTRY] = saved
        for name, value in entries.items():
            with zipfile.ZipFile(buffer, mode="a") as archive, archive.open(name, mode="w") as entry:
                th.save(value, entry)
        file = open_path(path, "w", verbose=0, suffix="zip")
        file.write(buffer.getvalue())
        if isinstance(path, (str, pathlib.Path)):
            file.close()

    @classmethod
    def load(
        cls: type[SelfKRegMixin],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfKRegMixin:
        """
        Load a model saved by this class, or a stock SB3 zip of its parent as a model without a prior.

        A stock zip keeps its MSE critic loss and ``kreg_coef=0`` unless ``critic_loss=...`` is given. A model
        trained with a callable action-space prior needs it again: ``load(path, prior=my_controller)``. The
        other arguments are SB3's :meth:`~stable_baselines3.common.base_class.BaseAlgorithm.load`'s.

        :param path: path to the file (or a file-like) where to load the agent from
        :param env: the new environment to run the loaded model on
        :param device: Device on which the code should run.
        :param custom_objects: Dictionary of objects to replace upon loading
        :param print_system_info: Whether to print system info from the saved model
        :param force_reset: Force call to ``reset()`` before training
        :param kwargs: extra arguments to change the model when loading (``prior=``: an action-space prior;
            ``step=``: the training step to run instead of the saved one; ``max_actor_bytes=``: the most bytes
            of actor weights, from which every member's cap follows, as for ``prior=``); the keep-the-prior
            options are checked as the constructor checks them, and ``residual`` cannot change
        :return: new model instance with loaded parameters
        """
        prior = kwargs.pop("prior", None)
        changed_options = [key for key in KEEP_PRIOR_KEYS if key in kwargs]
        # Every member capped and read once; SB3's loader reads the copy, so it reads no more than that.
        zipped = read_model_zip(path, kwargs.pop("max_actor_bytes", None))
        data, theta_k, action_saved = read_kreg_entries(zipped, device)
        if "residual" in kwargs and kwargs["residual"] is not data.get("residual", False):
            raise ValueError(
                f"residual={kwargs['residual']!r} on load, but {str(path)!r} was saved with "
                f"residual={data.get('residual', False)!r}: whether the actor is a residual on the prior is fixed "
                "when the model is made (its weights are the residual's or the whole policy's)"
            )
        custom_objects = dict(custom_objects or {})
        step = kwargs.pop("step", custom_objects.pop("step", None))
        if step is not None:  # given to load: it replaces what the zip says (checked in _settle_step)
            kwargs["step"] = step
        if "kreg_algo" not in data:
            # Saved by stock SB3: a model without a prior, trained with SB3's MSE critic loss.
            kwargs.setdefault("critic_loss", "mse")
        kreg_space = data.get("kreg_space", "weights")
        if prior is not None and kreg_space != "actions":
            raise ValueError(
                f"prior= on load re-supplies an action-space prior, but {path!r} was saved with "
                f"kreg_space={kreg_space!r} (its θᴷ is saved with it)"
            )
        model = super().load(
            zipped.as_file(),
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if theta_k is not None:
            model._set_theta_k(theta_k, zipped.where)
        if prior is not None:
            model.action_prior = load_action_prior(prior, model.observation_space, model.action_space, model.device)
            model.prior_info = model.action_prior.info
        elif action_saved is not None:
            model._set_action_prior_weights(action_saved, zipped.where)
        elif kreg_space == "actions" and model.prior_info is not None:
            source = model.prior_info.get("source")
            again = repr(source) if controller_name(source) is not None else "..."  # a controller's name loads it
            raise ValueError(
                f"{str(path)!r} was trained with the action-space prior {source!r}, a "
                f"callable that is not saved as weights: re-supply it, {cls.__name__}.load(path, prior={again})"
            )
        if changed_options:  # SB3 sets load's keyword arguments as they are: checked as the constructor checks them
            model._check_keep_prior_options()
        return model

    def _kreg_excluded_save_params(self) -> list[str]:
        # θᴷ and πᴷ: their own zip entries (see save). The schedule: rebuilt from kreg_coef in _setup_model.
        return ["kreg", "kreg_coef_schedule", "_prior_source", "action_prior", *self._keep_prior_excluded_save_params()]


def read_kreg_entries(
    path: str | pathlib.Path | io.BufferedIOBase | ModelZip, device: th.device | str
) -> tuple[dict[str, Any], dict[str, th.Tensor] | None, object | None]:
    """
    A model zip's ``data`` (read as JSON: nothing is unpickled), its θᴷ entry and its action-prior entry, each
    capped as ``prior=`` caps a prior file (:func:`~sb3_kreg.common.model_zip.read_model_zip`) and read with
    ``weights_only=True``.

    :param path: the zip, as SB3's ``load`` takes it (a file-like is read and rewound), or its members read
    :param device: where to put θᴷ
    :return: ``data``, θᴷ by actor parameter name (None without one) and what the action-prior entry holds
    :raises ValueError: naming the file and the member that is damaged, too large or of the wrong type
    """
    from sb3_kreg.common.prior import actor_state_from_policy_state

    zipped = path if isinstance(path, ModelZip) else read_model_zip(path)
    data = zipped.data()
    kreg_space = data.get("kreg_space", "weights")
    if kreg_space not in KREG_SPACES:
        raise ValueError(f"{zipped.where}: data.kreg_space is {kreg_space!r}, expected one of {KREG_SPACES}")
    prior_info = data.get("prior_info")
    if prior_info is not None and not (
        isinstance(prior_info, dict) and all(isinstance(value, str) for value in prior_info.values())
    ):
        raise ValueError(
            f"{zipped.where}: data.prior_info is {prior_info!r:.80}, expected null or an object of strings "
            "('source', 'sha256')"
        )
    if not isinstance(data.get("kreg_algo", ""), str):
        raise ValueError(f"{zipped.where}: data.kreg_algo is {data['kreg_algo']!r:.80}, expected an algorithm's name")
    if "kreg.pth" in zipped.members:  # SB3's loader would take it for a module's state dict
        raise ValueError(
            f"{zipped.where}: member 'kreg.pth' is not one sb3-kreg reads (θᴷ is the member {THETA_K_ENTRY!r})"
        )
    theta_k = None
    saved = zipped.tensors(THETA_K_ENTRY)
    if saved is not None:
        where = f"{zipped.where}: {THETA_K_ENTRY}"
        if not isinstance(saved, Mapping):
            raise ValueError(f"{where} holds a {type(saved).__name__}, expected θᴷ: the actor's tensors by name")
        state = actor_state_from_policy_state(saved, where)
        theta_k = {name: tensor.to(get_device(device)) for name, tensor in state.items()}
    return data, theta_k, zipped.tensors(ACTION_PRIOR_ENTRY)
